// Included by the video pass: bicubic sampling with Keys' kernel (parameter u_cubic_a),
// exactly as studio.core.render_video.sample_cubic does it (pixel centres at integer
// coordinates, tap indices clamped to [0, size - 1], float weights, 16 texel fetches).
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

vec3 sample_cubic(sampler2D tex, vec2 p, ivec2 size) {
    vec2 f = floor(p);
    vec4 wx = cubic_weights(p.x - f.x);
    vec4 wy = cubic_weights(p.y - f.y);
    ivec2 i = ivec2(f);
    ivec2 hi = size - 1;
    ivec4 xs = clamp(i.x + ivec4(-1, 0, 1, 2), 0, hi.x);
    vec3 acc = vec3(0.0);
    for (int j = 0; j < 4; ++j) {
        int y = clamp(i.y + j - 1, 0, hi.y);
        vec3 row = wx.x * texelFetch(tex, ivec2(xs.x, y), 0).rgb
                 + wx.y * texelFetch(tex, ivec2(xs.y, y), 0).rgb
                 + wx.z * texelFetch(tex, ivec2(xs.z, y), 0).rgb
                 + wx.w * texelFetch(tex, ivec2(xs.w, y), 0).rgb;
        acc += wy[j] * row;
    }
    return acc;
}
