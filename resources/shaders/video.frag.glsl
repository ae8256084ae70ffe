// Video pass: the canvas sampled (sharp: bilinear plus the detail that loses) where the
// manipulated face's pixel comes from, plus the model's appearance change, blended with
// the model's own appearance where an eye is stretched (fill weight; compiled in only with
// FILL 1: llvmpipe pays for a texture fetch under a uniform branch) and with the cavity
// colour in the mouth's gap (cavity weight). studio.render.video_gl prepends
// "#version 330" and "#define DELTA 0|1", "#define FILL 0|1", "#define CAVITY 0|1": each
// run of triangles is drawn with only the terms its weights use (llvmpipe computes a
// term under a branch for every pixel), the others being 0 there.
#include "sharp.glsl"

uniform sampler2D u_canvas;   // the canvas (its region written), RGB + detail, frame-sized
uniform sampler2D u_delta;    // appearance change, base frame, RGB32F
uniform sampler2D u_fill;     // what the fill blends in, RGB32F: labelled-frame patches or
                              // the model's own appearance (studio.core.fill_patches)
uniform vec2 u_fill_origin;   // the base texel of u_fill's first texel (0 for the model's)
uniform float u_fill_scale;   // u_fill's texels per base texel (1 for the model's)
uniform vec3 u_cavity;        // the oral cavity colour

noperspective in vec2 v_src;
noperspective in vec2 v_base;
noperspective in vec3 v_weight;
out vec4 f_colour;

void main() {
    vec3 c = sample_sharp(u_canvas, v_src);
#if DELTA
    float wd = clamp(v_weight.x, 0.0, 1.0);
    wd = wd * wd * (3.0 - 2.0 * wd);
    if (wd > 0.0) {
        c += wd * sample_linear(u_delta, v_base);
    }
#endif
#if FILL
    float wf = clamp(v_weight.y, 0.0, 1.0);
    if (wf > 0.0) {
        // FillTexture.coords: texel (b - origin + 0.5) * scale - 0.5, normalised
        vec2 q = (v_base - u_fill_origin + 0.5) * u_fill_scale;
        c = c * (1.0 - wf) + texture(u_fill, q / vec2(textureSize(u_fill, 0))).rgb * wf;
    }
#endif
#if CAVITY
    float wc = clamp(v_weight.z, 0.0, 1.0);
    wc = wc * wc * (3.0 - 2.0 * wc);
    if (wc > 0.0) {
        c = c * (1.0 - wc) + u_cavity * wc;
    }
#endif
    f_colour = vec4(clamp(c, 0.0, 1.0), 1.0);
}
