// Included by the video pass: sharp sampling of the canvas as
// studio.core.render_video.sample_sharp does it: one bilinear fetch of the RGBA texture
// whose alpha is the detail layer (grey minus its blur, plus 128/255), the detail that
// bilinear sampling loses put back in proportion to the fractional offset
//     rgb + u_sharpen * (fx (1 - fx) + fy (1 - fy)) * (a - 128/255).
// The texture must use LINEAR filtering and CLAMP_TO_EDGE; pixel centres at integers.
uniform float u_sharpen;

vec3 sample_sharp(sampler2D tex, vec2 p) {
    vec4 s = texture(tex, (p + 0.5) / vec2(textureSize(tex, 0)));
    vec2 f = fract(p);
    float g = u_sharpen * (f.x * (1.0 - f.x) + f.y * (1.0 - f.y));
    return s.rgb + g * (s.a - 128.0 / 255.0);
}

// Bilinear sampling by the texture unit (LINEAR filtering, CLAMP_TO_EDGE), texel centres
// at integer coordinates: for the smooth base-frame textures.
vec3 sample_linear(sampler2D tex, vec2 p) {
    return texture(tex, (p + 0.5) / vec2(textureSize(tex, 0))).rgb;
}
