// Video pass (studio.render.video_gl; CPU oracle studio.core.render_video): the extended
// face mesh (face triangles, then the ring's), unindexed, three vertices per triangle,
// uploaded in reverse order and drawn without a depth buffer: the lowest-numbered triangle
// is drawn last, so it wins where triangles overlap, as in the oracle (painter's order:
// the same pixels as a depth test on the triangle index, without the depth clear and test).
//
// Image x maps to window x + 0.5 (pixel centres
// at integers) and image row y to window row y, so a framebuffer read returns image rows
// top to bottom.
#version 330

layout(location = 0) in vec2 in_pos;     // output position, px
layout(location = 1) in vec2 in_src;     // canvas position, px (texel coordinates)
layout(location = 2) in vec2 in_base;    // base-frame position, texels
layout(location = 3) in vec3 in_weight;  // (appearance-change, fill, cavity) weights

uniform vec2 u_frame_size;

invariant gl_Position;
noperspective out vec2 v_src;
noperspective out vec2 v_base;
noperspective out vec3 v_weight;

void main() {
    vec2 ndc = (in_pos + 0.5) / u_frame_size * 2.0 - 1.0;
    gl_Position = vec4(ndc, 0.0, 1.0);
    v_src = in_src;
    v_base = in_base;
    v_weight = in_weight;
}
