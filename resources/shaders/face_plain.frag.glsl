// The warped texture with alpha 1: render() reads colour and coverage back.
#version 330
#include "bilinear.glsl"

uniform sampler2D u_texture;
noperspective in vec2 v_pos;
noperspective in vec2 v_tex;
out vec4 f_colour;

void main() {
    f_colour = vec4(sample_bilinear(u_texture, v_tex), 1.0);
}
