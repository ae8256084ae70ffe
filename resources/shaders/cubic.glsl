// Included by the video pass: bicubic sampling with Keys' kernel (parameter u_cubic_a) on
// the 4x4 neighbourhood less its corners, normalised, as studio.core.render_video.
// sample_cubic does it (pixel centres at integer coordinates, edge pixels repeated), in 5
// bilinear fetches: along each axis the two middle taps have positive weights, so one
// bilinear fetch between them, weighted by their sum, gives both; the middle 2x2 is one
// fetch, each of the four outer pairs another (the outer taps at texel centres).
// The texture must use LINEAR filtering and CLAMP_TO_EDGE. GPUs quantise the bilinear
// fraction (8 bits: 1/256 px), far below a level on any edge.
uniform float u_cubic_a;

vec4 cubic_weights(float t) {
    float a = u_cubic_a;
    float t2 = t * t;
    float t3 = t2 * t;
    return vec4(a * (t3 - 2.0 * t2 + t),
                (a + 2.0) * t3 - (a + 3.0) * t2 + 1.0,
                -(a + 2.0) * t3 + (2.0 * a + 3.0) * t2 - a * t,
                a * (t2 - t3));
}

vec3 sample_cubic(sampler2D tex, vec2 p) {
    vec2 f = floor(p);
    vec4 wx = cubic_weights(p.x - f.x);
    vec4 wy = cubic_weights(p.y - f.y);
    vec2 s12 = vec2(wx.y + wx.z, wy.y + wy.z);  // the middle taps' weights together
    vec2 inv = 1.0 / vec2(textureSize(tex, 0));
    vec2 c12 = (f + vec2(wx.z, wy.z) / s12 + 0.5) * inv;  // between the middle taps
    vec2 c0 = (f - 0.5) * inv;                            // the outer taps' centres
    vec2 c3 = (f + 2.5) * inv;
    float w_c = s12.x * s12.y;
    float w_l = wx.x * s12.y;
    float w_r = wx.w * s12.y;
    float w_t = s12.x * wy.x;
    float w_b = s12.x * wy.w;
    vec3 acc = w_c * texture(tex, c12).rgb
             + w_l * texture(tex, vec2(c0.x, c12.y)).rgb
             + w_r * texture(tex, vec2(c3.x, c12.y)).rgb
             + w_t * texture(tex, vec2(c12.x, c0.y)).rgb
             + w_b * texture(tex, vec2(c12.x, c3.y)).rgb;
    return acc / (w_c + w_l + w_r + w_t + w_b);
}

// Bilinear sampling by the texture unit (LINEAR filtering, CLAMP_TO_EDGE), texel centres
// at integer coordinates: for the smooth base-frame textures.
vec3 sample_linear(sampler2D tex, vec2 p) {
    return texture(tex, (p + 0.5) / vec2(textureSize(tex, 0))).rgb;
}
