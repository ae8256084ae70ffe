// Included by the face fragment shaders: distance to the mesh's outer boundary.
// Needs the flat varyings v_a, v_b, v_c of face.vert.glsl.
// The boundary segments (ax, ay, bx, by) in image coordinates, updated every frame.
#define MAX_BOUNDARY_EDGES 512

layout(std140) uniform Boundary {
    vec4 u_edges[MAX_BOUNDARY_EDGES];
};
uniform int u_n_edges;

// Euclidean distance from p (image coordinates) to the nearest boundary segment.
float boundary_distance(vec2 p) {
    float best = 3.0e38;
    for (int i = 0; i < u_n_edges; ++i) {
        vec4 e = u_edges[i];
        vec2 ab = e.zw - e.xy;
        vec2 ap = p - e.xy;
        float ll = dot(ab, ab);
        float t = ll > 0.0 ? clamp(dot(ap, ab) / ll, 0.0, 1.0) : 0.0;
        vec2 q = ap - t * ab;
        best = min(best, dot(q, q));
    }
    return sqrt(best);
}

flat in vec3 v_a;
flat in vec3 v_b;
flat in vec3 v_c;

// min(boundary_distance(p), limit), skipping the loop over the edges where a lower bound
// already reaches the limit: the distance is 1-Lipschitz, so it is at least
// d(corner) - |p - corner| for each corner of the fragment's triangle.
float boundary_distance_upto(vec2 p, float limit) {
    float lower = max(max(v_a.z - distance(p, v_a.xy), v_b.z - distance(p, v_b.xy)),
                      v_c.z - distance(p, v_c.xy));
    if (lower >= limit) {
        return limit;
    }
    return min(boundary_distance(p), limit);
}
