/* Resource model: partitioning ray streams over the 64-byte BVH (DESIGN.md
 * "Partitioning"). Variants: partition-inplace (RT_INPLACE 1,
 * [bvh2_partitioning_inplace]) and partition-copy (RT_INPLACE 0,
 * [bvh2_partitioning_copy]).
 *
 * Depth-first recursion that keeps memory bounded: a task (record, child,
 * size) partitions the first `size` ray ids so that the rays hitting that
 * child's box come first (count c); an inner child is then entered with c
 * (its child 0 first, then its child 1 with the same c: reordering a prefix
 * keeps the set of its entries); a leaf child intersects its c rays with its
 * triangles, one ray per lane. inplace: the ray-id list of RT_PACKET_RAYS
 * entries plus two counters in LDS (4 x (rays + 2) bytes), partitioned in
 * place block by block as DESIGN.md describes (test a front block; prefix
 * sum; save the end elements the rejected ones displace; barrier; write kept,
 * rejected and saved; move the pointers). copy: each recursion level writes
 * its kept rays to its own list in global memory (per workgroup, one list per
 * level), since a sibling must still read its parent's list. The task stack
 * (record, child, size[, level]) lives in LDS.
 *
 * Must follow the partition-* Warp kernels in: packet and workgroup size,
 * where the task stack and (for copy) the level lists live, the block loop
 * of the in-place partition, and what a lane keeps in registers (here the
 * ray is reloaded and RtPre recomputed for every block). Where those kernels
 * differ, change this rendering to match them.
 */
#include "rt_common.h"

#ifndef RT_INPLACE
#define RT_INPLACE 1
#endif
#define RT_LEVELS RT_TASK_STACK

static inline int rt_test_child(__global const RtRay *rays, __global const int2 *hits, int r, RtNode nd, int child)
{
    float tmin, tmax;
    RtPre pre = rt_load_ray(rays, r, &tmin, &tmax);
    float best_t = as_float(hits[r].y);
    float3 lo = child ? rt_node_lo1(nd) : rt_node_lo0(nd);
    float3 hi = child ? rt_node_hi1(nd) : rt_node_hi0(nd);
    return rt_box(&pre, lo, hi, tmin, best_t) >= 0.0f;
}

RT_KERNEL void traverse(__global const RtRay *rays, __global const RtNode *nodes, __global const RtTri *tris,
                        __global int2 *hits, __global int *level_lists, int n_rays, int any_hit)
{
    __local int task_rec[RT_TASK_STACK], task_size[RT_TASK_STACK];   /* size * 2 + child */
    __local int scan[RT_WG_SIZE];
#if RT_INPLACE
    __local int list[RT_PACKET_RAYS + 2];                /* ray ids, then task depth and a spare counter */
#define DEPTH list[RT_PACKET_RAYS]
#else
    __local int depth_word[1];
#define DEPTH depth_word[0]
    __local int task_level[RT_TASK_STACK];
    __global int *lists = level_lists + (size_t)rt_group_id() * RT_PACKET_RAYS * (RT_LEVELS + 1);
#endif
    int lid = rt_local_id();
    int first_ray = rt_group_id() * RT_PACKET_RAYS;
    int packet = n_rays - first_ray < RT_PACKET_RAYS ? n_rays - first_ray : RT_PACKET_RAYS;
    for (int j = lid; j < packet; j += RT_WG_SIZE) {
#if RT_INPLACE
        list[j] = first_ray + j;
#else
        lists[j] = first_ray + j;
#endif
        hits[first_ray + j] = (int2)(-1, as_int(rays[first_ray + j].d.w));
    }
    if (lid == 0) {
        task_rec[0] = 0; task_size[0] = packet * 2 + 1;
        task_rec[1] = 0; task_size[1] = packet * 2 + 0;
#if !RT_INPLACE
        task_level[0] = 0; task_level[1] = 0;
#endif
        DEPTH = 2;
    }
    rt_barrier();
    while (true) {
        int top = DEPTH;
        if (top == 0)
            break;
        int rec = task_rec[top - 1], size = task_size[top - 1] >> 1, child = task_size[top - 1] & 1;
#if !RT_INPLACE
        int level = task_level[top - 1];
        __global int *in = lists + level * RT_PACKET_RAYS, *out = in + RT_PACKET_RAYS;
#endif
        rt_barrier();
        RtNode nd = nodes[rec];                            /* the same address in every lane */
        int ref = child ? nd.link.y : nd.link.x, cnt = child ? nd.link.w : nd.link.z;
        int kept = 0;
#if RT_INPLACE
        int f = 0, b = size;
        while (f < b) {
            int last = b - f <= RT_WG_SIZE;
            int n = last ? b - f : ((b - f) / 2 < RT_WG_SIZE ? (b - f) / 2 : RT_WG_SIZE);
            int x = lid < n ? list[f + lid] : -1;
            int keep = x >= 0 && rt_test_child(rays, hits, x, nd, child);
            int k;
            int pos = rt_scan(scan, keep, &k);
            int r = n - k;
            int saved = (!last && lid < r) ? list[b - r + lid] : -1;
            rt_barrier();
            if (x >= 0)
                list[keep ? f + pos : b - r + (lid - pos)] = x;
            if (saved >= 0)
                list[f + k + lid] = saved;
            rt_barrier();
            f += k;
            b -= r;
        }
        kept = f;
#define RAY_AT(i) list[i]
#else
        for (int ch = 0; ch < size; ch += RT_WG_SIZE) {
            int x = ch + lid < size ? in[ch + lid] : -1;
            int keep = x >= 0 && rt_test_child(rays, hits, x, nd, child);
            int k;
            int pos = rt_scan(scan, keep, &k);
            if (keep)
                out[kept + pos] = x;
            kept += k;
        }
#define RAY_AT(i) out[i]
#endif
        if (ref < 0 && cnt > 0) {
            for (int ch = 0; ch < kept; ch += RT_WG_SIZE) {
                if (ch + lid < kept) {
                    int r = RAY_AT(ch + lid);
                    float tmin, tmax;
                    RtPre pre = rt_load_ray(rays, r, &tmin, &tmax);
                    int2 h = hits[r];
                    float best_t = as_float(h.y);
                    int best = h.x;
                    if (!(any_hit && best >= 0)) {
                        rt_leaf(&pre, tris, -1 - ref, cnt, tmin, &best_t, &best, any_hit);
                        if (best != h.x)
                            hits[r] = (int2)(best, as_int(best_t));
                    }
                }
            }
        }
        rt_barrier();
        if (lid == 0) {
            int sp = top - 1;
            if (ref >= 0 && kept > 0 && sp + 2 <= RT_TASK_STACK) {
                task_rec[sp] = ref; task_size[sp] = kept * 2 + 1;
                task_rec[sp + 1] = ref; task_size[sp + 1] = kept * 2 + 0;
#if !RT_INPLACE
                task_level[sp] = level + 1; task_level[sp + 1] = level + 1;
#endif
                sp += 2;
            }
            DEPTH = sp;
        }
        rt_barrier();
    }
}
