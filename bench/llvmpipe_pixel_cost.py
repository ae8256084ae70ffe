"""What a pixel of the GL video pass costs on llvmpipe, by triangle size and shader term
(issue 8, point 6: why the pass costs what it costs).

A 560 px square of a 1080p frame (313,600 pixels, about the face's 250k) is drawn with the
video pass's own programs (``resources/shaders/video.*.glsl``: ``plain`` = the sharp sample
of the canvas, as the ring and the face with no appearance change; ``change`` = plus the
appearance change's float fetch) and, for comparison, a constant colour and a single
RGBA8 fetch with LINEAR or NEAREST filtering, the square cut into 2 (a rectangle, which
llvmpipe rasterises whole) to 512 triangles (the face's mesh: ~155 triangles of 1,000-2,500
px at 1080p). Printed: CPU ns per pixel (every thread of the process; the best of three
runs of 20 draws), with the machine and its load average.

Usage: ``.venv/bin/python bench/llvmpipe_pixel_cost.py [--sizes 1,2,4,8,16]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _machine import gl_renderer, load_average, print_machine

W, H, S = 1920, 1080, 560

FLAT_FS = """uniform sampler2D u_canvas;
noperspective in vec2 v_src;
out vec4 f_colour;
void main() {
#if FETCH
    f_colour = texture(u_canvas, (v_src + 0.5) / vec2(textureSize(u_canvas, 0)));
#else
    f_colour = vec4(0.2, 0.4, 0.6, 1.0);
#endif
}
"""


def grid(n: int) -> np.ndarray:
    """(2 n^2 * 3, 9) float32 vertices: the square cut into n x n cells of two triangles,
    sampling the canvas 0.37, 0.21 px off (a sub-pixel warp), weights 1."""
    g = np.linspace(0, S, n + 1)
    x, y = np.meshgrid(g, g)
    p = np.stack([x, y], -1).reshape(-1, 2) + [700.3, 300.2]
    i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    tri = p[np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])]
    v = np.concatenate([tri, tri + [0.37, 0.21], tri * 0.1, np.ones(tri.shape[:2] + (3,))], -1)
    return v.reshape(-1, 9).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,2,4,8,16", help="cells per side (2 n^2 triangles)")
    args = ap.parse_args()
    import moderngl

    from studio.render.gl import create_context, load_shader

    print_machine(("gl", gl_renderer()))
    ctx = create_context()
    rng = np.random.default_rng(0)
    canvas = ctx.texture((W, H), 4, rng.integers(0, 256, (H, W, 4), np.uint8).tobytes())
    canvas.repeat_x = canvas.repeat_y = False
    delta = ctx.texture(
        (130, 137), 3, rng.normal(0, 0.1, (137, 130, 3)).astype("f4").tobytes(), dtype="f4"
    )
    delta.filter = (moderngl.LINEAR, moderngl.LINEAR)
    fbo = ctx.framebuffer([ctx.texture((W, H), 4)])
    vert, frag = load_shader("video.vert.glsl"), load_shader("video.frag.glsl")
    head = "#version 330\n#define FILL 0\n#define CAVITY 0\n"
    programs = {
        "constant colour": ("#version 330\n#define FETCH 0\n" + FLAT_FS, moderngl.LINEAR),
        "one fetch, NEAREST": ("#version 330\n#define FETCH 1\n" + FLAT_FS, moderngl.NEAREST),
        "one fetch, LINEAR": ("#version 330\n#define FETCH 1\n" + FLAT_FS, moderngl.LINEAR),
        "video pass: plain": (head + "#define DELTA 0\n" + frag, moderngl.LINEAR),
        "video pass: change": (head + "#define DELTA 1\n" + frag, moderngl.LINEAR),
    }
    sizes = [int(s) for s in args.sizes.split(",")]
    vbos = {n: ctx.buffer(grid(n).tobytes()) for n in sizes}
    print(f"load {load_average()}; CPU ns per pixel, {S}x{S} px square cut into triangles:")
    print(f"  {'program':22s}" + "".join(f"{2 * n * n:>8d}" for n in sizes) + "  triangles")
    for name, (src, filt) in programs.items():
        prog = ctx.program(vertex_shader=vert, fragment_shader=src)
        for k, v in (("u_frame_size", (W, H)), ("u_sharpen", 1.4), ("u_canvas", 0), ("u_delta", 1)):
            if k in prog:
                prog[k].value = v
        canvas.filter = (filt, filt)
        canvas.use(0)
        delta.use(1)
        fbo.use()
        row = []
        for n in sizes:
            vao = ctx.vertex_array(
                prog,
                [(vbos[n], "2f 2f 2f 3f", "in_pos", "in_src", "in_base", "in_weight")],
                skip_errors=True,
            )
            for _ in range(3):
                vao.render()
            ctx.finish()
            best = np.inf
            for _ in range(3):
                c = time.process_time()
                for _ in range(20):
                    vao.render()
                ctx.finish()
                best = min(best, (time.process_time() - c) / 20)
            row.append(f"{1e9 * best / S / S:8.1f}")
            vao.release()
        print(f"  {name:22s}" + "".join(row))
        prog.release()
    print(f"load average at the end: {load_average()}")
    ctx.release()


if __name__ == "__main__":
    main()
