/* Resource model: single ray per lane, stack traversal of the 64-byte BVH.
 * Variants: stack-lds, stack-global, stack-scratch (RT_PLACEMENT 0, 1, 2) and
 * implicit-stack-lds (RT_PLACEMENT 0 with RT_TREELETS 1).
 *
 * Must follow kernels/stack_traversal.py (stack-*), line for line in what it
 * keeps live across the loop: the ray's RtPre, tmin, best_t, best, the node
 * ref, the stack pointer; the loop "fetch node -> box test both children ->
 * triangles of hit leaf children, child 0's first, as one run -> push the far
 * and descend into the near inner child, or descend into the only one, or
 * pop". Stack placement as in its docstring table: LDS per lane contiguous or
 * interleaved (stride 64), global per lane contiguous, scratch as a private
 * array indexed by the stack pointer (the compiler must spill it to scratch).
 * The traversal statistics the Warp kernel writes (nodes, tris, max_sp) are
 * instrumentation and left out here. With RT_TREELETS (implicit-stack-lds) it
 * must follow the implicit-stack-lds Warp kernel: nodes visited child 0 first
 * (pre-order, so record indices only grow), and a lane whose next node lies
 * at or beyond the current treelet's end waits for the treelet that holds it;
 * the treelet ends come from the treelet table (wave-uniform loads). If that
 * kernel differs, change this rendering to match it.
 */
#include "rt_common.h"

#ifndef RT_PLACEMENT
#define RT_PLACEMENT 0      /* 0 LDS, 1 global, 2 scratch (private array) */
#endif
#ifndef RT_TREELETS
#define RT_TREELETS 0
#endif

#if RT_PLACEMENT == 0
#if RT_LDS_INTERLEAVED
/* stride = workgroup size: Warp's (i * 64 + j) for the default one-wave workgroup */
#define STACK(i) lds_stack[(i) * RT_WG_SIZE + lid]
#else
#define STACK(i) lds_stack[lid * RT_STACK_ENTRIES + (i)]
#endif
#elif RT_PLACEMENT == 1
#define STACK(i) gstack[(size_t)gid * RT_STACK_ENTRIES + (i)]
#else
#define STACK(i) pstack[i]
#endif

RT_KERNEL void traverse(__global const RtRay *rays, __global const RtNode *nodes, __global const RtTri *tris,
                        __global int2 *hits, __global rt_stack_t *gstack, __global const int *treelet_end,
                        int n_treelets, int n_rays, int any_hit)
{
    int lid = rt_local_id();
    int gid = rt_global_id();
#if RT_PLACEMENT == 0
    __local rt_stack_t lds_stack[RT_STACK_ENTRIES * RT_WG_SIZE];
#elif RT_PLACEMENT == 2
    rt_stack_t pstack[RT_STACK_ENTRIES];
#endif
    if (gid >= n_rays)
        return;
    float tmin, best_t;
    RtPre pre = rt_load_ray(rays, gid, &tmin, &best_t);
    int best = -1, sp = 0, node = 0, status = 0;
#if RT_TREELETS
    for (int k = 0; k < n_treelets && node >= 0; ++k) {
        int end = treelet_end[k];
        while (node >= 0 && node < end) {
#else
    {
        while (true) {
#endif
            RtNode nd = nodes[node];
            float t0, t1;
            int hit = rt_box2(&pre, nd, tmin, best_t, &t0, &t1);
            int r0 = nd.link.x, r1 = nd.link.y;
            int n0 = ((hit & 1) && r0 < 0) ? nd.link.z : 0;
            int n1 = ((hit & 2) && r1 < 0) ? nd.link.w : 0;
            if (n0 + n1 > 0) {
                int done = rt_leaf(&pre, tris, -1 - r0, n0, tmin, &best_t, &best, any_hit);
                if (!done)
                    done = rt_leaf(&pre, tris, -1 - r1, n1, tmin, &best_t, &best, any_hit);
                if (done) { node = -1; break; }
            }
            int in0 = (hit & 1) && r0 >= 0, in1 = (hit & 2) && r1 >= 0;
            if (in0 && in1) {
                if (sp >= RT_STACK_ENTRIES) { status = 1; node = -1; break; }
#if RT_TREELETS
                int swap = 0;                       /* pre-order: child 0 first */
#else
                int swap = t1 < t0;
#endif
                STACK(sp) = (rt_stack_t)(swap ? r0 : r1);
                ++sp;
                node = swap ? r1 : r0;
            } else if (in0 || in1) {
                node = in0 ? r0 : r1;
            } else {
                if (sp == 0) { node = -1; break; }
                --sp;
                node = STACK(sp);
            }
        }
    }
    hits[gid] = (status != 0 || best < 0) ? (int2)(-1, as_int(INFINITY)) : (int2)(best, as_int(best_t));
}
