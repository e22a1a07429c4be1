/* Single ray per lane, stackless traversal of the 32-byte skip-link nodes
 * (simt_raycast/layout.py SkipLayout): the rendering of the traced kernel
 * (kernels/stackless_traversal.py) for Fiji. Variants: stackless (RT_TREELETS 0)
 * and implicit (RT_TREELETS 1, treelet schedule).
 *
 * Each RT_PC(NAME, ...) marks the access of pc NAME of stackless_traversal.program
 * (tests/test_compiled_regions.py proves it from the compiled code). The loop is the
 * Warp kernel's: "fetch the node at i -> box test -> missed: i = skip; hit leaf: test
 * its triangles (first = word >> 4, count = word & 15), then i = skip; hit inner:
 * i = i + 1" until i reaches the record count; an any-hit ray leaves at its first hit.
 * Implicit adds the Warp kernel's treelet loop: treelet k holds records below
 * min((k + 1) T, M) for T records a treelet (computed from k: no table is read);
 * TREELET heads each pass, a lane whose next record lies in it marks TREELET_ENTER and
 * advances while its next record lies below the bound, and a lane whose next record
 * lies beyond waits for the treelet that holds it. With RT_INDEXED (triangle_layout
 * "indexed") a leaf's triangles are read as RadeonRays' skip-link kernel reads them
 * (rt_leaf_indexed in rt_common.h): a face's three vertex indices, then its three
 * 16-byte vertices (FETCH_FACE, FETCH_V0..2). The traversal statistics and the
 * traced kernel's depth bookkeeping are instrumentation and left out. If the Warp
 * kernels change, change this rendering to match.
 */
#include "rt_common.h"

#ifndef RT_TREELETS
#define RT_TREELETS 0
#endif
#ifndef RT_INDEXED
#define RT_INDEXED 0        /* 1: the indexed triangle layout (faces, then vertices) */
#endif

#if RT_INDEXED
#define RT_TRIS __global const RtFace *faces, __global const float3 *verts
#define RT_LEAF(pre, first, count, tmin, best_t, best, any_hit) \
    rt_leaf_indexed(pre, faces, verts, first, count, tmin, best_t, best, any_hit)
#else
#define RT_TRIS __global const RtTri *tris
#define RT_LEAF(pre, first, count, tmin, best_t, best, any_hit) \
    rt_leaf(pre, tris, first, count, tmin, best_t, best, any_hit)
#endif

RT_KERNEL void traverse(__global const RtRay *rays, __global const RtSkipNode *nodes, RT_TRIS,
                        __global int2 *hits, int treelet_nodes, int n_records, int n_rays, int any_hit)
{
    int gid = rt_global_id();
    if (gid >= n_rays)
        return;
    float tmin, best_t;
    RT_PC(LOAD_RAY, gid);
    RtPre pre = rt_load_ray(rays, gid, &tmin, &best_t);
    int best = -1, i = 0;
    int end = n_records;
#if RT_TREELETS
    int k = 0;
#endif
    while (true) {
#if RT_TREELETS
        if (i >= n_records)
            break;
        RT_PC(TREELET, k);
        end = (k + 1) * treelet_nodes < n_records ? (k + 1) * treelet_nodes : n_records;
        ++k;
        if (i >= end)
            continue;               /* parked until the wave reaches the treelet of its next record */
        RT_PC(TREELET_ENTER, 0);
#endif
        while (i < end) {
            RT_PC(FETCH_NODE, i);
            RtSkipNode nd = nodes[i];
            float t = rt_box(&pre, rt_skip_lo(nd), rt_skip_hi(nd), tmin, best_t);
            int skip = rt_skip_next(nd), word = rt_skip_leaf(nd);
            if (t < 0.0f) {
                i = skip;
            } else if (word >= 0) {
                if (RT_LEAF(&pre, word >> 4, word & 15, tmin, &best_t, &best, any_hit)) {
                    i = n_records;
                    break;
                }
                i = skip;
            } else {
                i = i + 1;
            }
        }
#if !RT_TREELETS
        break;
#endif
    }
    RT_PC(STORE_HIT, gid);
    hits[gid] = best < 0 ? (int2)(-1, as_int(INFINITY)) : (int2)(best, as_int(best_t));
}
