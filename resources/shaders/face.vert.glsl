// Face mesh vertex shader, shared by every face pass (plain, composite, band statistics).
//
// The vertex buffer is unindexed: three vertices per triangle, in triangle order, so
// gl_VertexID / 3 is the triangle index. Its depth grows with the index; with the depth
// test LESS the lowest-numbered triangle wins where triangles overlap (folded meshes),
// as in the CPU oracle (studio.core.render_cpu).
//
// Pixel centres are at integer image coordinates: image x maps to window x + 0.5.
// Without flipping, image row y lands on window row y, so a framebuffer read returns
// image rows top to bottom.
#version 330

// The triangle this vertex belongs to, the same for its three vertices: each corner's
// output-frame position (x, y) and its distance to the mesh boundary (z).
layout(location = 0) in vec3 in_a;
layout(location = 1) in vec3 in_b;
layout(location = 2) in vec3 in_c;
layout(location = 3) in vec2 in_tex;  // base-frame texel coordinates (x, y) of this vertex

uniform vec2 u_frame_size;    // (W, H) of the output frame in pixels
uniform float u_flip_y;       // 1: image row 0 at window row 0 (offscreen); -1: at the top
uniform float u_n_triangles;

invariant gl_Position;
noperspective out vec2 v_pos;  // image coordinates of the fragment centre
noperspective out vec2 v_tex;  // texel coordinates (texel centres at integers)
flat out vec3 v_a;             // the triangle's corners, for boundary_distance_upto
flat out vec3 v_b;
flat out vec3 v_c;

void main() {
    int corner = gl_VertexID % 3;
    vec2 in_pos = corner == 0 ? in_a.xy : (corner == 1 ? in_b.xy : in_c.xy);
    vec2 ndc = (in_pos + 0.5) / u_frame_size * 2.0 - 1.0;
    float depth = (float(gl_VertexID / 3) + 0.5) / u_n_triangles * 2.0 - 1.0;
    gl_Position = vec4(ndc.x, ndc.y * u_flip_y, depth, 1.0);
    v_pos = in_pos;
    v_tex = in_tex;
    v_a = in_a;
    v_b = in_b;
    v_c = in_c;
}
