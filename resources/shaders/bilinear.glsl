// Included by the face fragment shaders: bilinear texture sampling done in the shader,
// exactly as studio.core.render_cpu.sample_bilinear does it (texel centres at integer
// coordinates, edge texels repeated, float weights). GPUs filter with 8-bit weights;
// doing it here makes the GL result agree with the CPU oracle on any hardware.
vec3 sample_bilinear(sampler2D tex, vec2 p) {
    ivec2 size = textureSize(tex, 0);
    p = clamp(p, vec2(0.0), vec2(size - 1));
    ivec2 i0 = min(ivec2(floor(p)), max(size - 2, ivec2(0)));
    ivec2 i1 = min(i0 + 1, size - 1);
    vec2 f = p - vec2(i0);
    vec3 top = mix(texelFetch(tex, i0, 0).rgb, texelFetch(tex, ivec2(i1.x, i0.y), 0).rgb, f.x);
    vec3 bot = mix(texelFetch(tex, ivec2(i0.x, i1.y), 0).rgb, texelFetch(tex, i1, 0).rgb, f.x);
    return mix(top, bot, f.y);
}
