// Colour-matching statistics: for face pixels within u_band_px of the boundary, add up
// the rendered face and the reference frame (count, sums and sums of squares per channel)
// with integer atomics into a storage buffer. No colour output: this pass draws into a
// depth-only framebuffer, and early depth tests keep one fragment per pixel (the
// lowest-numbered triangle, as in the CPU oracle).
//
// Layout: 256 buckets of 16 uints; a pixel's bucket is (x mod 16) + 16 (y mod 16), so a
// bucket receives at most ceil(W/16) ceil(H/16) pixels. Every addend is below 2^16, so
// no bucket word can overflow for frames up to 16.7 megapixels, with no carry handling
// (branch-free: atomics are the cost of this pass on a software rasteriser).
//   0 count; 1-3 face sum; 4-6 face squares, low 16 bits; 7-9 face squares, high 16 bits;
//   10-12 frame sum; 13-15 frame squares.
// Face values are quantised to 1/65535, frame values are the 8-bit pixel values.
#version 430
#include "boundary.glsl"
#include "bilinear.glsl"

layout(early_fragment_tests) in;

layout(std430, binding = 0) buffer Stats {
    uint s[];
};

uniform sampler2D u_texture;
uniform sampler2D u_reference;  // the original frame, image row y at texel row y
uniform float u_band_px;
noperspective in vec2 v_pos;
noperspective in vec2 v_tex;

void main() {
    if (boundary_distance_upto(v_pos, u_band_px + 1.0) > u_band_px) {
        return;
    }
    ivec2 ij = ivec2(floor(v_pos + 0.5));
    uint base = uint((ij.x & 15) + 16 * (ij.y & 15)) * 16u;
    uvec3 f = uvec3(clamp(sample_bilinear(u_texture, v_tex), 0.0, 1.0) * 65535.0 + 0.5);
    uvec3 r = uvec3(texelFetch(u_reference, ij, 0).rgb * 255.0 + 0.5);
    uvec3 f2 = f * f;
    atomicAdd(s[base], 1u);
    for (int c = 0; c < 3; ++c) {
        uint k = base + uint(c);
        atomicAdd(s[k + 1u], f[c]);
        atomicAdd(s[k + 4u], f2[c] & 0xFFFFu);
        atomicAdd(s[k + 7u], f2[c] >> 16);
        atomicAdd(s[k + 10u], r[c]);
        atomicAdd(s[k + 13u], r[c] * r[c]);
    }
}
