// Full-viewport quad showing the video frame behind the face (for on-screen views).
#version 330

uniform float u_flip_y;  // -1 puts image row 0 at the top of the viewport
out vec2 v_uv;

void main() {
    vec2 corner = vec2(float(gl_VertexID & 1), float((gl_VertexID >> 1) & 1));
    v_uv = corner;
    vec2 ndc = corner * 2.0 - 1.0;
    gl_Position = vec4(ndc.x, ndc.y * u_flip_y, 0.0, 1.0);
}
