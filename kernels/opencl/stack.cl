/* Single ray per lane, stack traversal of the 64-byte BVH: the rendering of the traced
 * kernel (kernels/stack_traversal.py) for Fiji. Variants: stack-lds, stack-global,
 * stack-scratch (RT_PLACEMENT 0, 1, 2) and implicit-stack-lds (RT_PLACEMENT 0 with
 * RT_TREELETS 1).
 *
 * Each RT_PC(NAME, ...) marks the access of pc NAME of stack_traversal.program, with
 * the kind, width and address space the trace records for it; tests/test_compiled_regions.py
 * proves it from the compiled code. The control flow is the Warp kernel's, statement for
 * statement: "fetch node -> box test both children -> one triangle loop over the hit
 * leaf children, child 0's first -> (treelets: defer the hit inner children of later
 * treelets) -> push the far and descend into the near inner child, or descend into the
 * only one, or pop", the overflow test before a push, the any-hit exit after the
 * triangle loop. Stack placement as in its docstring table: LDS per lane contiguous or
 * interleaved (stride 64), global per lane contiguous, scratch as a private array
 * indexed by the stack pointer (the compiler must spill it to scratch). The traversal
 * statistics the Warp kernel writes (nodes, tris, max_sp, treelets) and the traced
 * kernel's depth stack are instrumentation and left out, as is the input-file
 * triangle id the Warp kernel looks up for the caller (the trace records neither).
 *
 * With RT_TREELETS (implicit-stack-lds) it follows the Warp kernel's treelet schedule:
 * TREELET, a wave-uniform scalar load of the treelet's end from the treelet table, heads
 * each pass; a lane with work in the treelet (TREELET_ENTER) scans its deferred entries,
 * kept at the top of the same per-lane array (RESUME_LOAD), takes the first of this
 * treelet as its node and pushes the others (RESUME_PUSH), packing the rest (DEFER_KEEP);
 * inside the node loop a hit inner child at or beyond the treelet's end is deferred
 * (DEFER), not visited.
 *
 * RT_INLINE_LEAF (node_layout "bvh2-inline-64") follows the Warp kernel's
 * inline-leaf branch, RadeonRays' intersect_bvh2_lds.cl loop (commit ff90589,
 * L108-197): every node is one 64-byte fetch (FETCH_NODE); a leaf (child 0
 * record < 0) tests the triangle stored in it (LEAF_TRI, a marker) and pops; an
 * inner node tests both child boxes. RT_SPILL (global_stack_entries > 0, LDS only)
 * follows its spilling LDS stack (L142-156, L184-196): STACK(0) holds the
 * sentinel (STACK_INIT); a push onto a full LDS stack first copies slots
 * 1 .. E-1 to the next block of the ray's RT_GLOBAL_STACK_ENTRIES-entry global
 * stack (SPILL_LOAD, SPILL_STORE), a pop that reads the sentinel (POP of slot 0)
 * copies the last block back (REFILL_LOAD, REFILL_STORE) and reads slot E-1
 * (REFILL_POP). Both copy loops stay rolled (#pragma unroll 1) so that each traced
 * pair is one compiled iteration: one ds_read_b32 and one flat_store_dword, or one
 * flat_load_dword and one ds_write_b32 (unrolled, clang pairs the LDS accesses
 * into ds_read2/ds_write2_b32; the memory traffic is the same 15 dwords). With
 * both RT_SPILL and RT_TREELETS the deferred references live in the ray's global
 * stack from its top (DEFER, RESUME_LOAD, DEFER_KEEP are global accesses), and a
 * resumed reference pushed onto a full LDS stack spills it with the second copy of
 * the spill loop (RESUME_SPILL_LOAD, RESUME_SPILL_STORE), as in the Warp kernel.
 * If the Warp kernel changes, change this rendering to match it.
 */
#include "rt_common.h"

#ifndef RT_PLACEMENT
#define RT_PLACEMENT 0      /* 0 LDS, 1 global, 2 scratch (private array) */
#endif
#ifndef RT_TREELETS
#define RT_TREELETS 0
#endif
#ifndef RT_INLINE_LEAF
#define RT_INLINE_LEAF 0    /* 1: node layout bvh2-inline-64 (the triangle in the leaf node) */
#endif
#ifndef RT_SPILL
#define RT_SPILL 0          /* 1: a full LDS stack spills to the ray's global stack (RT_PLACEMENT 0 only) */
#endif
#ifndef RT_GLOBAL_STACK_ENTRIES
#define RT_GLOBAL_STACK_ENTRIES 32
#endif
#if RT_SPILL && RT_PLACEMENT != 0
#error "only an LDS stack spills (RT_SPILL needs RT_PLACEMENT 0)"
#endif

#if RT_INLINE_LEAF
typedef RtInlineNode RtNodeT;
#else
typedef RtNode RtNodeT;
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
/* the ray's global stack of a spilling LDS stack: per ray contiguous, as RadeonRays' stack + STACK_SIZE * index */
#define SPILLED(i) gstack[(size_t)gid * RT_GLOBAL_STACK_ENTRIES + (i)]

#define RT_NO_REF 2147483647        /* no deferred reference: above every record index */

RT_KERNEL void traverse(__global const RtRay *rays, __global const RtNodeT *nodes, __global const RtTri *tris,
                        __global int2 *hits, __global rt_stack_t *gstack, __global const int *restrict treelet_end,
                        int n_rays, int any_hit)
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
    RT_PC(LOAD_RAY, gid);
    RtPre pre = rt_load_ray(rays, gid, &tmin, &best_t);
    int best = -1, sp = 0, node = 0, status = 0;
    int finished = 0;
#if RT_SPILL
    int nb = 0;                             /* blocks in the global stack */
    RT_PC(STACK_INIT, 0);
    STACK(0) = (rt_stack_t)-1;              /* the sentinel */
    sp = 1;
#endif
#if RT_TREELETS
    int n_def = 0, min_def = RT_NO_REF, k = 0, have = 1;
    int tl_end = RT_NO_REF;
#endif
    while (true) {
#if RT_TREELETS
        if (!have && n_def == 0)
            break;
        RT_PC(TREELET, k);
        tl_end = treelet_end[k];
        ++k;
        /* the Warp kernel's "continue" (a lane is parked until the wave reaches the treelet of
         * its next node) as an if around the rest of the pass: the same control flow */
        if (have || min_def < tl_end) {
            RT_PC(TREELET_ENTER, 0);
            int kept = 0;
            min_def = RT_NO_REF;
            for (int i = 0; i < n_def; ++i) {
#if RT_SPILL
                RT_PC(RESUME_LOAD, RT_GLOBAL_STACK_ENTRIES - 1 - i);
                int e = SPILLED(RT_GLOBAL_STACK_ENTRIES - 1 - i);
#else
                int slot = RT_STACK_ENTRIES - 1 - i;
                RT_PC(RESUME_LOAD, slot);
                int e = STACK(slot);
#endif
                if (e < tl_end) {
                    if (have) {
#if RT_SPILL
                        if (sp == RT_STACK_ENTRIES) {
                            /* the LDS part is full: spill it below the deferred references */
                            if ((nb + 1) * RT_STACK_ENTRIES + n_def > RT_GLOBAL_STACK_ENTRIES) {
                                status = 1;
                                finished = 1;
                                break;
                            }
#pragma unroll 1
                            for (int s = 1; s < RT_STACK_ENTRIES; ++s) {
                                RT_PC(RESUME_SPILL_LOAD, s);
                                rt_stack_t v = STACK(s);
                                RT_PC(RESUME_SPILL_STORE, nb * RT_STACK_ENTRIES + s);
                                SPILLED(nb * RT_STACK_ENTRIES + s) = v;
                            }
                            ++nb;
                            sp = 1;
                        }
#endif
                        RT_PC(RESUME_PUSH, sp);
                        STACK(sp) = (rt_stack_t)e;
                        ++sp;
                    } else {
                        node = e;
                        have = 1;
                    }
                } else {
                    if (kept != i) {
#if RT_SPILL
                        RT_PC(DEFER_KEEP, RT_GLOBAL_STACK_ENTRIES - 1 - kept);
                        SPILLED(RT_GLOBAL_STACK_ENTRIES - 1 - kept) = (rt_stack_t)e;
#else
                        RT_PC(DEFER_KEEP, RT_STACK_ENTRIES - 1 - kept);
                        STACK(RT_STACK_ENTRIES - 1 - kept) = (rt_stack_t)e;
#endif
                    }
                    ++kept;
                    min_def = e < min_def ? e : min_def;
                }
            }
            n_def = kept;
#if RT_SPILL
            if (finished)
                break;
#endif
#endif
            while (true) {
                RT_PC(FETCH_NODE, node);
                RtNodeT nd = nodes[node];
#if RT_INLINE_LEAF
                float t0 = 0.0f, t1 = 0.0f;
                int r0 = rt_inline_ref0(nd), r1 = rt_inline_ref1(nd);
                int in0 = 0, in1 = 0;
                if (r0 < 0) {
                    /* a leaf: the triangle came with the node (its .w words are not read) */
                    RT_PC(LEAF_TRI, 0);
                    RtTri tri = {nd.f0, nd.f1, nd.f2};
                    float t = rt_triangle(&pre, tri, tmin, best_t);
                    if (t >= 0.0f) {
                        best_t = t;
                        best = rt_inline_id(nd);
                        if (any_hit) {
                            finished = 1;
                            break;
                        }
                    }
                } else {
                    int hit = rt_box2_inline(&pre, nd, tmin, best_t, &t0, &t1);
                    in0 = hit & 1;
                    in1 = hit >> 1;
                }
#else
                float t0, t1;
                int hit = rt_box2(&pre, nd, tmin, best_t, &t0, &t1);
                int r0 = nd.link.x, r1 = nd.link.y;
                int n0 = ((hit & 1) && r0 < 0) ? nd.link.z : 0;
                int n1 = ((hit & 2) && r1 < 0) ? nd.link.w : 0;
                if (n0 + n1 > 0) {
                    /* triangles of the hit leaf children, child 0's first, as one run */
                    int f0 = -1 - r0, f1 = -1 - r1 - n0;
                    for (int kk = 0; kk < n0 + n1; ++kk) {
                        int ti = kk < n0 ? f0 + kk : f1 + kk;
                        RT_PC(FETCH_TRI, ti);
                        float t = rt_triangle(&pre, tris[ti], tmin, best_t);
                        if (t >= 0.0f) {
                            best_t = t;
                            best = ti;
                            if (any_hit)
                                break;
                        }
                    }
                    if (any_hit && best >= 0) {
                        finished = 1;
                        break;
                    }
                }
                int in0 = (hit & 1) && r0 >= 0, in1 = (hit & 2) && r1 >= 0;
#endif
#if RT_TREELETS
                /* children of a later treelet are deferred, not visited */
#if RT_SPILL
#define RT_DEFER_FULL (nb * RT_STACK_ENTRIES + n_def >= RT_GLOBAL_STACK_ENTRIES)
#define RT_DEFERRED(j) SPILLED(RT_GLOBAL_STACK_ENTRIES - 1 - (j))
#define RT_DEFER_SLOT (RT_GLOBAL_STACK_ENTRIES - 1 - n_def)
#else
#define RT_DEFER_FULL (sp + n_def >= RT_STACK_ENTRIES)
#define RT_DEFERRED(j) STACK(RT_STACK_ENTRIES - 1 - (j))
#define RT_DEFER_SLOT (RT_STACK_ENTRIES - 1 - n_def)
#endif
                if (in0 && r0 >= tl_end) {
                    if (RT_DEFER_FULL) { status = 1; finished = 1; break; }
                    RT_PC(DEFER, RT_DEFER_SLOT);
                    RT_DEFERRED(n_def) = (rt_stack_t)r0;
                    ++n_def;
                    min_def = r0 < min_def ? r0 : min_def;
                    in0 = 0;
                }
                if (in1 && r1 >= tl_end) {
                    if (RT_DEFER_FULL) { status = 1; finished = 1; break; }
                    RT_PC(DEFER, RT_DEFER_SLOT);
                    RT_DEFERRED(n_def) = (rt_stack_t)r1;
                    ++n_def;
                    min_def = r1 < min_def ? r1 : min_def;
                    in1 = 0;
                }
                int n_used = sp + n_def;
#else
                int n_used = sp;
#endif
                if (in0 && in1) {
#if RT_SPILL
                    if (sp == RT_STACK_ENTRIES) {
                        /* the LDS stack is full: spill its RT_STACK_ENTRIES - 1 entries to the next global block */
#if RT_TREELETS
                        if ((nb + 1) * RT_STACK_ENTRIES + n_def > RT_GLOBAL_STACK_ENTRIES) {
#else
                        if ((nb + 1) * RT_STACK_ENTRIES > RT_GLOBAL_STACK_ENTRIES) {
#endif
                            status = 1;
                            finished = 1;
                            break;
                        }
#pragma unroll 1
                        for (int s = 1; s < RT_STACK_ENTRIES; ++s) {
                            RT_PC(SPILL_LOAD, s);
                            rt_stack_t v = STACK(s);
                            RT_PC(SPILL_STORE, nb * RT_STACK_ENTRIES + s);
                            SPILLED(nb * RT_STACK_ENTRIES + s) = v;
                        }
                        ++nb;
                        sp = 1;
                    }
                    (void)n_used;
#else
                    if (n_used >= RT_STACK_ENTRIES) { status = 1; finished = 1; break; }
#endif
                    int swap = t1 < t0;
                    RT_PC(PUSH, sp);
                    STACK(sp) = (rt_stack_t)(swap ? r0 : r1);
                    ++sp;
                    node = swap ? r1 : r0;
                } else if (in0 || in1) {
                    node = in0 ? r0 : r1;
                } else {
#if RT_SPILL
                    --sp;
                    RT_PC(POP, sp);
                    node = STACK(sp);
                    if (sp == 0) {
                        /* the sentinel: refill from the last global block, or the traversal is over */
                        if (nb == 0) {
                            sp = 1;                 /* the sentinel stays in slot 0 (the next treelet pass) */
                            break;
                        }
                        --nb;
#pragma unroll 1
                        for (int s = 1; s < RT_STACK_ENTRIES; ++s) {
                            RT_PC(REFILL_LOAD, nb * RT_STACK_ENTRIES + s);
                            rt_stack_t v = SPILLED(nb * RT_STACK_ENTRIES + s);
                            RT_PC(REFILL_STORE, s);
                            STACK(s) = v;
                        }
                        sp = RT_STACK_ENTRIES - 1;
                        RT_PC(REFILL_POP, sp);
                        node = STACK(sp);
                    }
#else
                    if (sp == 0)
                        break;
                    --sp;
                    RT_PC(POP, sp);
                    node = STACK(sp);
#endif
                }
            }
#if RT_TREELETS
            if (finished)
                break;
            have = 0;
        }
#else
        break;
#endif
    }
    RT_PC(STORE_HIT, gid);
    hits[gid] = (status != 0 || best < 0) ? (int2)(-1, as_int(INFINITY)) : (int2)(best, as_int(best_t));
}
