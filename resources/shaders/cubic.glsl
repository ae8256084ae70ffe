// Included by the video pass: bicubic sampling with Keys' kernel (parameter u_cubic_a), as
// studio.core.render_video.sample_cubic does it (pixel centres at integer coordinates,
// edge pixels repeated), in 9 bilinear fetches instead of 16 texel fetches: along each
// axis the two middle taps have positive weights, so one bilinear fetch between them,
// weighted by their sum, gives both (the outer taps are fetched at texel centres).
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
    vec3 sx = vec3(wx.x, wx.y + wx.z, wx.w);  // weights of the three fetch columns
    vec3 sy = vec3(wy.x, wy.y + wy.z, wy.w);
    vec3 cx = vec3(f.x - 1.0, f.x + wx.z / sx.y, f.x + 2.0) + 0.5;  // their centres
    vec3 cy = vec3(f.y - 1.0, f.y + wy.z / sy.y, f.y + 2.0) + 0.5;
    vec2 inv = 1.0 / vec2(textureSize(tex, 0));
    cx *= inv.x;
    cy *= inv.y;
    vec3 acc = vec3(0.0);
    for (int j = 0; j < 3; ++j) {
        vec3 row = sx.x * texture(tex, vec2(cx.x, cy[j])).rgb
                 + sx.y * texture(tex, vec2(cx.y, cy[j])).rgb
                 + sx.z * texture(tex, vec2(cx.z, cy[j])).rgb;
        acc += sy[j] * row;
    }
    return acc;
}

// Bilinear sampling by the texture unit (LINEAR filtering, CLAMP_TO_EDGE), texel centres
// at integer coordinates: for the smooth base-frame textures.
vec3 sample_linear(sampler2D tex, vec2 p) {
    return texture(tex, (p + 0.5) / vec2(textureSize(tex, 0))).rgb;
}
