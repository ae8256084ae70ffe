// Video pass: the canvas sampled (bicubic, Keys) where the manipulated face's pixel comes
// from, plus the model's appearance change (faded across the ring), blended with the
// model's own appearance where an eye is stretched (fill weight) and with the cavity
// colour in the mouth's gap (cavity weight).
#version 330
#include "cubic.glsl"

uniform sampler2D u_canvas;   // the canvas (its source box written), RGBA8, frame-sized
uniform sampler2D u_delta;    // appearance change, base frame, RGB32F
uniform sampler2D u_fill;     // the model's own appearance, base frame, RGB32F
uniform int u_use_fill;
uniform vec3 u_cavity;        // the oral cavity colour

noperspective in vec2 v_src;
noperspective in vec2 v_base;
noperspective in vec3 v_weight;
out vec4 f_colour;

void main() {
    vec3 c = sample_cubic(u_canvas, v_src);
    float wd = clamp(v_weight.x, 0.0, 1.0);
    wd = wd * wd * (3.0 - 2.0 * wd);
    if (wd > 0.0) {
        c += wd * sample_linear(u_delta, v_base);
    }
    if (u_use_fill != 0) {
        float wf = clamp(v_weight.y, 0.0, 1.0);
        if (wf > 0.0) {
            c = c * (1.0 - wf) + sample_linear(u_fill, v_base) * wf;
        }
    }
    float wc = clamp(v_weight.z, 0.0, 1.0);
    wc = wc * wc * (3.0 - 2.0 * wc);
    if (wc > 0.0) {
        c = c * (1.0 - wc) + u_cavity * wc;
    }
    f_colour = vec4(clamp(c, 0.0, 1.0), 1.0);
}
