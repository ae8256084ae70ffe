#version 330

uniform sampler2D u_frame;
in vec2 v_uv;
out vec4 f_colour;

void main() {
    f_colour = vec4(texture(u_frame, v_uv).rgb, 1.0);
}
