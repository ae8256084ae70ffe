// The warped texture, colour-matched (face * gain + offset) and feathered: the alpha is
// smoothstep(0, feather, distance to the boundary); fixed-function blending
// (SRC_ALPHA, ONE_MINUS_SRC_ALPHA) mixes it into the frame already in the target.
#version 330
#include "boundary.glsl"
#include "bilinear.glsl"

uniform sampler2D u_texture;
uniform vec3 u_gain;
uniform vec3 u_offset;
uniform float u_feather_px;
noperspective in vec2 v_pos;
noperspective in vec2 v_tex;
out vec4 f_colour;

void main() {
    vec3 c = clamp(sample_bilinear(u_texture, v_tex) * u_gain + u_offset, 0.0, 1.0);
    float a = 1.0;
    if (u_feather_px > 0.0) {
        a = smoothstep(0.0, u_feather_px, boundary_distance_upto(v_pos, u_feather_px));
    }
    f_colour = vec4(c, a);
}
