/* Shared pieces of the OpenCL C resource models (see kernels/resources.py).
 *
 * These files are not a second ray tracer: they exist so that LLVM's AMDGPU
 * backend can tell us what each traversal kernel costs on Fiji (gfx803) in
 * VGPRs, SGPRs, LDS and scratch, and how many VALU instructions the box and
 * triangle tests take. Each kernel file says where it must follow its Warp
 * kernel; this header must follow kernels/intersect.py (the tests) and
 * simt_raycast/layout.py (the records).
 *
 * Compiled with -nogpulib, so no OpenCL built-in function may be called
 * (each would become an external call with a calling-convention stack that
 * inflates scratch and registers): work-item ids, barriers and atomics use
 * clang's target builtins, min/max are compare-selects as in intersect.py.
 */
#ifndef RT_COMMON_H
#define RT_COMMON_H

/* ---- parameters: defaults are those of the Warp side ------------------- */

#ifndef RT_STACK_ENTRIES            /* stack capacity, entries (traverse.run stack_entries) */
#define RT_STACK_ENTRIES 64
#endif
#ifndef RT_STACK_ENTRY_BYTES        /* 4: int32 node ref; 2: 16-bit entries */
#define RT_STACK_ENTRY_BYTES 4
#endif
#ifndef RT_LDS_INTERLEAVED          /* LDS stack: 1 = entry i of lane j at i*64+j; 0 = j*E+i */
#define RT_LDS_INTERLEAVED 1
#endif
#ifndef RT_WG_SIZE                  /* work-items per workgroup */
#define RT_WG_SIZE 64
#endif
#ifndef RT_PACKET_RAYS              /* cooperative kernels: rays a workgroup owns */
#define RT_PACKET_RAYS 64
#endif
#ifndef RT_TASK_STACK               /* cooperative kernels: workgroup task-stack entries */
#define RT_TASK_STACK 64
#endif
#ifndef RT_TRI_EXACT_FALLBACK       /* watertight test: re-evaluate zero edge functions in double */
#define RT_TRI_EXACT_FALLBACK 1
#endif

#if RT_STACK_ENTRY_BYTES == 4
typedef int rt_stack_t;
#elif RT_STACK_ENTRY_BYTES == 2
typedef ushort rt_stack_t;          /* node ref must then be below 65536 */
#else
#error "RT_STACK_ENTRY_BYTES must be 2 or 4"
#endif

#define RT_WAVE 64                  /* GCN wavefront size */
#define RT_KERNEL __kernel __attribute__((reqd_work_group_size(RT_WG_SIZE, 1, 1)))

/* ---- work-item ids and synchronisation without the device library ------ */

#define rt_local_id() ((int)__builtin_amdgcn_workitem_id_x())
#define rt_group_id() ((int)__builtin_amdgcn_workgroup_id_x())
#define rt_global_id() (rt_group_id() * RT_WG_SIZE + rt_local_id())

/* Region anchor of a traced pc: the statement on the line after RT_PC(NAME, value) holds
 * pc NAME's memory access (value names what it addresses, for the reader). It compiles to
 * nothing, so the code is that of an unmarked kernel; a -g build maps each memory
 * instruction to its source line, and so to its pc (issue 13's region test; the notes of
 * notes/compiled-regions.md). An access to a ray list (rt_list_load, rt_list_store) has an
 * LDS and a global instruction: they are pcs NAME_L and NAME_G of the program. */
#define RT_PC(name, value) do { } while (0)

/* barrier(CLK_LOCAL_MEM_FENCE | CLK_GLOBAL_MEM_FENCE). LLVM's AMDGPU backend emits no
 * s_barrier when the workgroup fits one wave (reqd_work_group_size <= 64): a wave runs in
 * lockstep (LLVM r299659, 2017); the traces record barriers for the same workgroups. */
#define rt_barrier()                                             \
    do {                                                         \
        __builtin_amdgcn_fence(__ATOMIC_RELEASE, "workgroup");   \
        __builtin_amdgcn_s_barrier();                            \
        __builtin_amdgcn_fence(__ATOMIC_ACQUIRE, "workgroup");   \
    } while (0)

/* ---- records (simt_raycast/layout.py) ---------------------------------- */

/* Bvh2Layout, 64 bytes: c0 lo xyz, c0 hi xyz, c1 lo xyz, c1 hi xyz, ref0, ref1, n0, n1;
 * read as four dwordx4 loads. */
typedef struct { float4 f0, f1, f2; int4 link; } RtNode;
/* SkipLayout, 32 bytes: lo xyz, hi xyz, skip, leaf word (-1 inner, first*16+count). */
typedef struct { float4 f0, f1; } RtSkipNode;
/* TriangleLayout, 48 bytes: v0 xyz id, v1 xyz pad, v2 xyz pad. */
typedef struct { float4 v0, v1, v2; } RtTri;
/* Bvh4Layout, 128 bytes: the four slots' lo x, hi x, lo y, hi y, lo z, hi z, refs, counts;
 * read as eight dwordx4 loads. */
typedef struct { float4 lo_x, hi_x, lo_y, hi_y, lo_z, hi_z; int4 ref, cnt; } RtNode4;
/* 32-byte ray: origin xyz tmin, direction xyz tmax (stack_traversal.RAY_BYTES). */
typedef struct { float4 o, d; } RtRay;
/* Bvh2InlineLayout, 64 bytes (RadeonRays intersect_bvh2_lds.cl bvh_node): inner node c0 lo xyz ref0,
 * c0 hi xyz -1, c1 lo xyz ref1, c1 hi xyz -1; leaf v0 xyz -1, v1 xyz mesh, v2 xyz -1, 0 0 0 id.
 * Read as four dwordx4 loads, a leaf's triangle with them. */
typedef struct { float4 f0, f1, f2, f3; } RtInlineNode;
/* IndexedTriangleLayout face, 20 bytes: vertex indices i0 i1 i2, shape, prim (RadeonRays Face); the
 * vertices are 16-byte float3 (an OpenCL float3 is 16 bytes). */
typedef struct { int i0, i1, i2, shape, prim; } RtFace;

#define rt_node_lo0(n) ((float3)((n).f0.x, (n).f0.y, (n).f0.z))
#define rt_node_hi0(n) ((float3)((n).f0.w, (n).f1.x, (n).f1.y))
#define rt_node_lo1(n) ((float3)((n).f1.z, (n).f1.w, (n).f2.x))
#define rt_node_hi1(n) ((float3)((n).f2.y, (n).f2.z, (n).f2.w))
#define rt_skip_lo(n) ((float3)((n).f0.x, (n).f0.y, (n).f0.z))
#define rt_skip_hi(n) ((float3)((n).f0.w, (n).f1.x, (n).f1.y))
#define rt_skip_next(n) (as_int((n).f1.z))
#define rt_skip_leaf(n) (as_int((n).f1.w))
#define rt_inline_ref0(n) (as_int((n).f0.w))  /* < 0: a leaf (RadeonRays INVALID_ADDR) */
#define rt_inline_ref1(n) (as_int((n).f2.w))
#define rt_inline_id(n) (as_int((n).f3.w))    /* a leaf's input triangle id */

/* ---- per-ray constants (intersect.precompute) -------------------------- */

typedef struct {
    float3 org, inv_dir;
    int kx, ky, kz;
    float sx, sy, sz;
    float dkx, dky, dkz;
} RtPre;

#define RT_MIN_DIR 1.0e-30f
/* 1 + 2 gamma(3) for float32 (intersect.BOX_FAR_SCALE; Ize, JCGT 2(2), 2013) */
#define RT_BOX_FAR_SCALE 1.0000003576278687f

/* fmin / fmax (v_min_f32 / v_max_f32). intersect.py writes compare-selects,
 * which cost a CPU one instruction each; the two agree on every value a slab
 * test produces (never NaN: finite or +inf boxes, finite nonzero inv_dir),
 * and a GCN kernel would use these (a compare-select is two VALU ops). */
#define rt_min(a, b) __builtin_fminf(a, b)
#define rt_max(a, b) __builtin_fmaxf(a, b)
static inline float rt_pick(float3 v, int k) { return k == 0 ? v.x : (k == 1 ? v.y : v.z); }

static inline float rt_safe_inv(float x)
{
    if (__builtin_fabsf(x) < RT_MIN_DIR)
        return x < 0.0f ? -1.0f / RT_MIN_DIR : 1.0f / RT_MIN_DIR;
    return 1.0f / x;
}

static inline RtPre rt_precompute(float3 org, float3 d)
{
    RtPre p;
    p.org = org;
    p.inv_dir = (float3)(rt_safe_inv(d.x), rt_safe_inv(d.y), rt_safe_inv(d.z));
    float ax = __builtin_fabsf(d.x), ay = __builtin_fabsf(d.y), az = __builtin_fabsf(d.z);
    int kz = 2;
    if (ax >= ay && ax >= az)
        kz = 0;
    else if (ay >= az)
        kz = 1;
    int kx = (kz + 1) % 3, ky = (kx + 1) % 3;
    if (rt_pick(d, kz) < 0.0f) { int t = kx; kx = ky; ky = t; }
    p.kx = kx; p.ky = ky; p.kz = kz;
    p.dkx = rt_pick(d, kx); p.dky = rt_pick(d, ky); p.dkz = rt_pick(d, kz);
    p.sx = p.dkx / p.dkz; p.sy = p.dky / p.dkz; p.sz = 1.0f / p.dkz;
    return p;
}

/* ---- box test (intersect.ray_box) --------------------------------------- */

/* Entry distance into [lo, hi] within [tmin, tmax], or -1. */
static inline float rt_box(const RtPre *p, float3 lo, float3 hi, float tmin, float tmax)
{
    float3 t0 = (lo - p->org) * p->inv_dir;
    float3 t1 = (hi - p->org) * p->inv_dir;
    float tnear = rt_max(rt_max(rt_min(t0.x, t1.x), rt_min(t0.y, t1.y)), rt_max(rt_min(t0.z, t1.z), tmin));
    float tfar = rt_min(rt_min(rt_max(t0.x, t1.x), rt_max(t0.y, t1.y)), rt_max(t0.z, t1.z)) * RT_BOX_FAR_SCALE;
    tfar = rt_min(tfar, tmax);
    return tnear <= tfar ? tnear : -1.0f;
}

/* The box-test block of a 64-byte node (stack_traversal.py after FETCH_NODE):
 * both slab tests and the hit flags (an empty child, ref -1 count 0, is never
 * hit). Returns bit 0 / bit 1 for a hit child 0 / 1; entry distances in t0, t1. */
static inline int rt_box2(const RtPre *p, RtNode n, float tmin, float tmax, float *t0, float *t1)
{
    *t0 = rt_box(p, rt_node_lo0(n), rt_node_hi0(n), tmin, tmax);
    *t1 = rt_box(p, rt_node_lo1(n), rt_node_hi1(n), tmin, tmax);
    int hit0 = *t0 >= 0.0f && (n.link.x >= 0 || n.link.z > 0);
    int hit1 = *t1 >= 0.0f && (n.link.y >= 0 || n.link.w > 0);
    return hit0 | (hit1 << 1);
}

/* The box-test block of a 128-byte 4-wide node (mbvh_stream.py after FETCH_NODE): four slab
 * tests and the hit flags (an empty slot, ref -1 count 0, is never hit). Returns bit c for a
 * hit slot c; entry distances in t. */
static inline int rt_box4(const RtPre *p, RtNode4 n, float tmin, float tmax, float4 *t)
{
    t->x = rt_box(p, (float3)(n.lo_x.x, n.lo_y.x, n.lo_z.x), (float3)(n.hi_x.x, n.hi_y.x, n.hi_z.x), tmin, tmax);
    t->y = rt_box(p, (float3)(n.lo_x.y, n.lo_y.y, n.lo_z.y), (float3)(n.hi_x.y, n.hi_y.y, n.hi_z.y), tmin, tmax);
    t->z = rt_box(p, (float3)(n.lo_x.z, n.lo_y.z, n.lo_z.z), (float3)(n.hi_x.z, n.hi_y.z, n.hi_z.z), tmin, tmax);
    t->w = rt_box(p, (float3)(n.lo_x.w, n.lo_y.w, n.lo_z.w), (float3)(n.hi_x.w, n.hi_y.w, n.hi_z.w), tmin, tmax);
    int h = (t->x >= 0.0f && (n.ref.x >= 0 || n.cnt.x > 0)) | (t->y >= 0.0f && (n.ref.y >= 0 || n.cnt.y > 0)) << 1;
    h |= (t->z >= 0.0f && (n.ref.z >= 0 || n.cnt.z > 0)) << 2 | (t->w >= 0.0f && (n.ref.w >= 0 || n.cnt.w > 0)) << 3;
    return h;
}

/* The box-test block of a bvh2-inline-64 inner node (stack_traversal.py's inline branch after FETCH_NODE):
 * both slab tests (no empty children in this layout). Bit 0 / bit 1 for a hit child 0 / 1. */
static inline int rt_box2_inline(const RtPre *p, RtInlineNode n, float tmin, float tmax, float *t0, float *t1)
{
    *t0 = rt_box(p, n.f0.xyz, n.f1.xyz, tmin, tmax);
    *t1 = rt_box(p, n.f2.xyz, n.f3.xyz, tmin, tmax);
    return (*t0 >= 0.0f) | ((*t1 >= 0.0f) << 1);
}

/* ---- triangle test (intersect._watertight; Woop, Benthin, Wald, JCGT 2(1), 2013) --
 * The vertices are loaded as the record's three dwordx4 pieces and put into
 * the shear's axis order in registers (the Warp kernel indexes memory at a
 * per-ray offset instead; the VALU work of that indexing moves to address
 * arithmetic there). Distance from the plane as intersect.py explains. */
static inline float rt_triangle(const RtPre *p, RtTri tri, float tmin, float tmax)
{
    float3 A = tri.v0.xyz - p->org, B = tri.v1.xyz - p->org, C = tri.v2.xyz - p->org;
    float akx = rt_pick(A, p->kx), aky = rt_pick(A, p->ky), akz = rt_pick(A, p->kz);
    float bkx = rt_pick(B, p->kx), bky = rt_pick(B, p->ky), bkz = rt_pick(B, p->kz);
    float ckx = rt_pick(C, p->kx), cky = rt_pick(C, p->ky), ckz = rt_pick(C, p->kz);
    float ax = akx - p->sx * akz, ay = aky - p->sy * akz;
    float bx = bkx - p->sx * bkz, by = bky - p->sy * bkz;
    float cx = ckx - p->sx * ckz, cy = cky - p->sy * ckz;
    float u = cx * by - cy * bx;
    float v = ax * cy - ay * cx;
    float w = bx * ay - by * ax;
#if RT_TRI_EXACT_FALLBACK
    /* RT_RARE (kernels/gcn.py): a lane enters this arm only for an edge function of exactly zero */
    if (u == 0.0f || v == 0.0f || w == 0.0f) {  /* RT_RARE */
        u = (float)((double)cx * (double)by - (double)cy * (double)bx);
        v = (float)((double)ax * (double)cy - (double)ay * (double)cx);
        w = (float)((double)bx * (double)ay - (double)by * (double)ax);
    }
#endif
    if ((u < 0.0f || v < 0.0f || w < 0.0f) && (u > 0.0f || v > 0.0f || w > 0.0f))
        return -1.0f;
    if (u + v + w == 0.0f)
        return -1.0f;
    float e1x = bkx - akx, e1y = bky - aky, e1z = bkz - akz;
    float e2x = ckx - akx, e2y = cky - aky, e2z = ckz - akz;
    float nx = e1y * e2z - e1z * e2y, ny = e1z * e2x - e1x * e2z, nz = e1x * e2y - e1y * e2x;
    float den = nx * p->dkx + ny * p->dky + nz * p->dkz;
    if (den == 0.0f)
        return -1.0f;
    float t = (nx * akx + ny * aky + nz * akz) / den;
    return (t < tmin || t > tmax) ? -1.0f : t;
}

/* ---- pieces the kernels share ------------------------------------------- */

static inline RtPre rt_load_ray(__global const RtRay *rays, int r, float *tmin, float *tmax)
{
    RtRay ray = rays[r];
    *tmin = ray.o.w;
    *tmax = ray.d.w;
    return rt_precompute(ray.o.xyz, ray.d.xyz);
}

/* Closest (any_hit == 0) or first (any_hit != 0) hit among count triangles from first.
 * Returns 1 when an any-hit ray is done. */
static inline int rt_leaf(const RtPre *p, __global const RtTri *tris, int first, int count, float tmin,
                          float *best_t, int *best, int any_hit)
{
    for (int k = 0; k < count; ++k) {
        RT_PC(FETCH_TRI, first + k);
        float t = rt_triangle(p, tris[first + k], tmin, *best_t);
        if (t >= 0.0f) {
            *best_t = t;
            *best = first + k;
            if (any_hit)
                return 1;
        }
    }
    return 0;
}

/* rt_leaf over the indexed layout (stackless_traversal.py's indexed leaves): per triangle, the face's
 * three vertex indices (one dwordx3 load of the 20-byte record), then its three vertices (dwordx4 each),
 * as RadeonRays intersect_bvh2_skiplinks.cl L144-155 reads them. */
static inline int rt_leaf_indexed(const RtPre *p, __global const RtFace *faces, __global const float3 *verts,
                                  int first, int count, float tmin, float *best_t, int *best, int any_hit)
{
    for (int k = 0; k < count; ++k) {
        __global const RtFace *f = faces + first + k;
        RT_PC(FETCH_FACE, first + k);
        int3 idx = (int3)(f->i0, f->i1, f->i2);
        RtTri tri;
        RT_PC(FETCH_V0, idx.x);
        tri.v0 = (float4)(verts[idx.x], 0.0f);
        RT_PC(FETCH_V1, idx.y);
        tri.v1 = (float4)(verts[idx.y], 0.0f);
        RT_PC(FETCH_V2, idx.z);
        tri.v2 = (float4)(verts[idx.z], 0.0f);
        float t = rt_triangle(p, tri, tmin, *best_t);
        if (t >= 0.0f) {
            *best_t = t;
            *best = first + k;
            if (any_hit)
                return 1;
        }
    }
    return 0;
}

/* The Warp kernels' single triangle run over the hit leaf children (child 0's n0
 * triangles from f0, then child 1's n1 from f1): one loop, so one FETCH_TRI region.
 * Returns the last triangle that shortened *best_t, or -1. */
static inline int rt_leaf_run(const RtPre *p, __global const RtTri *tris, int f0, int n0, int f1, int n1,
                              float tmin, float *best_t, int any_hit)
{
    int found = -1;
    for (int k = 0; k < n0 + n1; ++k) {
        int ti = k < n0 ? f0 + k : f1 + (k - n0);
        RT_PC(FETCH_TRI, ti);
        float t = rt_triangle(p, tris[ti], tmin, *best_t);
        if (t >= 0.0f) {
            *best_t = t;
            found = ti;
            if (any_hit)
                break;
        }
    }
    return found;
}

/* The same run over the hit leaf slots of a 4-wide node: n.x triangles from ~ref.x, then
 * n.y from ~ref.y, ... (mbvh_stream.py, slot order): one loop, one FETCH_TRI region. */
static inline int rt_leaf_run4(const RtPre *p, __global const RtTri *tris, int4 ref, int4 n, float tmin,
                               float *best_t, int any_hit)
{
    int found = -1;
    int a = n.x, b = a + n.y, c = b + n.z;
    for (int k = 0; k < c + n.w; ++k) {
        int ti = k < a ? -1 - ref.x + k : k < b ? -1 - ref.y + (k - a) : k < c ? -1 - ref.z + (k - b)
                                                                          : -1 - ref.w + (k - c);
        RT_PC(FETCH_TRI, ti);
        float t = rt_triangle(p, tris[ti], tmin, *best_t);
        if (t >= 0.0f) {
            *best_t = t;
            found = ti;
            if (any_hit)
                break;
        }
    }
    return found;
}

/* lo + hi of slot c of a 4-wide node (twice its box centre: an order key needs no halving). */
static inline float3 rt_box_centre4(RtNode4 n, int c)
{
    float4 lx = n.lo_x + n.hi_x, ly = n.lo_y + n.hi_y, lz = n.lo_z + n.hi_z;
    return c == 0 ? (float3)(lx.x, ly.x, lz.x) : c == 1 ? (float3)(lx.y, ly.y, lz.y)
         : c == 2 ? (float3)(lx.z, ly.z, lz.z) : (float3)(lx.w, ly.w, lz.w);
}

static inline float rt_dot(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

/* Component c of v (0..3), without a dynamically indexed private array (which would go to scratch). */
static inline int rt_pick4i(int4 v, int c) { return c == 0 ? v.x : c == 1 ? v.y : c == 2 ? v.z : v.w; }
static inline float rt_pick4f(float4 v, int c) { return c == 0 ? v.x : c == 1 ? v.y : c == 2 ? v.z : v.w; }

/* Entry i of a workgroup's ray-list arena: its first lds_entries entries live in LDS, the
 * rest in the workgroup's global region (the Warp side's list_addr). */
static inline int rt_list_load(__local const int *lds, __global const int *glob, int lds_entries, int i)
{
    if (i < lds_entries)
        return lds[i];
    return glob[i - lds_entries];
}

static inline void rt_list_store(__local int *lds, __global int *glob, int lds_entries, int i, int v)
{
    if (i < lds_entries)
        lds[i] = v;
    else
        glob[i - lds_entries] = v;
}

/* The wave's exclusive prefix count of lanes with x != 0 (ballot and mbcnt, VALU work),
 * and the wave's total in *total (popcount of the ballot, scalar). */
static inline int rt_wave_prefix(int x, int *total)
{
    ulong m = __builtin_amdgcn_uicmpl((ulong)(x != 0), 0ul, 33);  /* v_cmp_ne: the wave's ballot */
    *total = __builtin_popcountl(m);
    return __builtin_amdgcn_mbcnt_hi((uint)(m >> 32), __builtin_amdgcn_mbcnt_lo((uint)m, 0u));
}

/* Whether a ray of direction d meets child 1 first (ray_streaming.prefers_child1): along the
 * axis separating the children's box centres most, d points from child 1 towards child 0. */
static inline int rt_prefers_child1(RtNode n, float3 d)
{
    float3 c = (rt_node_lo1(n) + rt_node_hi1(n)) - (rt_node_lo0(n) + rt_node_hi0(n));
    float ax = __builtin_fabsf(c.x), ay = __builtin_fabsf(c.y), az = __builtin_fabsf(c.z);
    float cc = c.x, dd = d.x;
    if (ay > ax) { cc = c.y; dd = d.y; ax = ay; }
    if (az > ax) { cc = c.z; dd = d.z; }
    return dd * cc < 0.0f;
}

#endif /* RT_COMMON_H */
