/* Resource model: ray streaming over the 64-byte BVH, a workgroup cooperating
 * on one node at a time (DESIGN.md "Ray streaming"). Variants:
 *   stream-ray-inplace    RT_PER_CHILD 0, RT_INPLACE 1  [bvh2_static_threadPerRay_inplace]
 *   stream-ray-copy       RT_PER_CHILD 0, RT_INPLACE 0  [bvh2_static_threadPerRay_copy]
 *   stream-child-inplace  RT_PER_CHILD 1, RT_INPLACE 1  [bvh2_static_threadPerRayPerChild_inplace]
 *   stream-child-copy     RT_PER_CHILD 1, RT_INPLACE 0  [bvh2_static_threadPerRayPerChild_copy]
 *
 * The workgroup owns RT_PACKET_RAYS rays and a task stack in LDS of (node,
 * list offset, count). For the task on top, every lane reads the same node
 * record; each lane takes one ray of the node's ray list (per child: one
 * (ray, child) pair, two lanes a ray), loads the ray, tests the box(es),
 * intersects the triangles of hit leaf children and updates the ray's hit in
 * global memory; workgroup prefix sums in LDS give each ray that enters an
 * inner child its place in that child's list. Lists live in global memory
 * (a per-workgroup slab of ray ids): "copy" writes both child lists to new
 * space; "inplace" compacts child 0's list into the parent's own range (a
 * write never passes the read position) and only child 1's list takes new
 * space.
 *
 * Must follow the stream-* Warp kernels in: the packet size and workgroup
 * size, where the ray lists and the task stack live (LDS or global) and their
 * entry size, what a lane holds in registers (here it reloads the ray and
 * recomputes RtPre for each node, and keeps no hit state across nodes), the
 * order children are pushed, and how "inplace" reuses the list. Where those
 * kernels differ, change this rendering to match them.
 */
#include "rt_common.h"

#ifndef RT_PER_CHILD
#define RT_PER_CHILD 0
#endif
#ifndef RT_INPLACE
#define RT_INPLACE 1
#endif
#define RT_LIST_SLAB (RT_PACKET_RAYS * RT_TASK_STACK * 2)   /* ray-id entries per workgroup */

/* The hit of ray r: tri id and distance, as ints (a positive float orders as its bits). */
static inline void rt_hit_update(__global int2 *hits, int r, int tri, float t)
{
#if RT_PER_CHILD
    /* two lanes (one per child) may improve the same ray at once */
    int old = __atomic_fetch_min((__global int *)hits + 2 * r + 1, as_int(t), __ATOMIC_RELAXED);
    if (as_int(t) < old)
        hits[r].x = tri;
#else
    hits[r] = (int2)(tri, as_int(t));
#endif
}

RT_KERNEL void traverse(__global const RtRay *rays, __global const RtNode *nodes, __global const RtTri *tris,
                        __global int2 *hits, __global int *lists, int n_rays, int any_hit)
{
    __local int task_node[RT_TASK_STACK], task_off[RT_TASK_STACK], task_cnt[RT_TASK_STACK];
    __local int scan[RT_WG_SIZE];
    __local int shared[2];                       /* task-stack depth, list bump allocator */
    int lid = rt_local_id();
    int first_ray = rt_group_id() * RT_PACKET_RAYS;
    __global int *list = lists + (size_t)rt_group_id() * RT_LIST_SLAB;
    int packet = n_rays - first_ray < RT_PACKET_RAYS ? n_rays - first_ray : RT_PACKET_RAYS;
    for (int j = lid; j < packet; j += RT_WG_SIZE) {
        list[j] = first_ray + j;
        hits[first_ray + j] = (int2)(-1, as_int(rays[first_ray + j].d.w));
    }
    if (lid == 0) {
        task_node[0] = 0; task_off[0] = 0; task_cnt[0] = packet;
        shared[0] = 1; shared[1] = packet;
    }
    rt_barrier();
    while (true) {
        int top = shared[0];
        if (top == 0)
            break;
        int node = task_node[top - 1], off = task_off[top - 1], count = task_cnt[top - 1];
        int alloc = shared[1];
        rt_barrier();
        RtNode nd = nodes[node];                 /* the same address in every lane */
#if RT_INPLACE
        int base0 = off, base1 = alloc;
        alloc += count;
#else
        int base0 = alloc, base1 = alloc + count;
        alloc += 2 * count;
#endif
        int c0 = 0, c1 = 0;
#if RT_PER_CHILD
        const int step = RT_WG_SIZE / 2;
        int child = lid & 1, slot = lid >> 1;
#else
        const int step = RT_WG_SIZE;
        int slot = lid;
#endif
        for (int ch = 0; ch < count; ch += step) {
            int idx = ch + slot;
            int r = idx < count ? list[off + idx] : -1;
            int f0 = 0, f1 = 0;
            if (r >= 0) {
                float tmin, tmax;
                RtPre pre = rt_load_ray(rays, r, &tmin, &tmax);
                int2 h = hits[r];
                float best_t = as_float(h.y);
                int best = h.x;
                bool done = any_hit && best >= 0;
#if RT_PER_CHILD
                float3 lo = child ? rt_node_lo1(nd) : rt_node_lo0(nd);
                float3 hi = child ? rt_node_hi1(nd) : rt_node_hi0(nd);
                int ref = child ? nd.link.y : nd.link.x, cnt = child ? nd.link.w : nd.link.z;
                float t = done ? -1.0f : rt_box(&pre, lo, hi, tmin, best_t);
                if (t >= 0.0f && ref < 0 && cnt > 0) {
                    if (rt_leaf(&pre, tris, -1 - ref, cnt, tmin, &best_t, &best, any_hit) || best != h.x)
                        rt_hit_update(hits, r, best, best_t);
                } else if (t >= 0.0f && ref >= 0) {
                    f0 = child == 0;
                    f1 = child == 1;
                }
#else
                float t0, t1;
                int hit = done ? 0 : rt_box2(&pre, nd, tmin, best_t, &t0, &t1);
                int r0 = nd.link.x, r1 = nd.link.y;
                int n0 = ((hit & 1) && r0 < 0) ? nd.link.z : 0;
                int n1 = ((hit & 2) && r1 < 0) ? nd.link.w : 0;
                if (n0 + n1 > 0) {
                    int fin = rt_leaf(&pre, tris, -1 - r0, n0, tmin, &best_t, &best, any_hit);
                    if (!fin)
                        fin = rt_leaf(&pre, tris, -1 - r1, n1, tmin, &best_t, &best, any_hit);
                    if (best != h.x)
                        rt_hit_update(hits, r, best, best_t);
                    if (fin)
                        hit = 0;
                }
                f0 = (hit & 1) && r0 >= 0;
                f1 = (hit & 2) && r1 >= 0;
#endif
            }
            int t0s, t1s;
            int p0 = rt_scan(scan, f0, &t0s);    /* its barriers order the list reads before the writes */
            int p1 = rt_scan(scan, f1, &t1s);
            if (f0)
                list[base0 + c0 + p0] = r;
            if (f1)
                list[base1 + c1 + p1] = r;
            c0 += t0s;
            c1 += t1s;
        }
        rt_barrier();
        if (lid == 0) {
            int sp = top - 1;
            /* child 1 below child 0, so child 0 is traversed first */
            if (c1 > 0 && sp < RT_TASK_STACK) { task_node[sp] = nd.link.y; task_off[sp] = base1; task_cnt[sp] = c1; ++sp; }
            if (c0 > 0 && sp < RT_TASK_STACK) { task_node[sp] = nd.link.x; task_off[sp] = base0; task_cnt[sp] = c0; ++sp; }
            shared[0] = sp;
            shared[1] = alloc;
        }
        rt_barrier();
    }
}
