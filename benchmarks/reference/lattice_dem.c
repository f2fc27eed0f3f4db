/*
 * lattice_dem.c -- single-thread reference DEM of the dem-jax benchmark scene.
 *
 * The figure the JAX engine is measured against: a carefully compiled, single-thread DEM
 * of the same scene engineered the way LAMMPS does it, and doing the same physics as
 * dem_jax (creep contacts, tension and Coulomb rules, shear-history projection, velocity
 * Verlet with rotation).  See benchmarks/reference/README.md.
 *
 * Engineering (LAMMPS-class):
 *   - binned (cell) Verlet neighbour list, cutoff r_i + r_j + skin, rebuilt only when some
 *     particle moved more than skin/2 since the last build (checked every step);
 *   - half list: each pair once, owned by its lower index, forces applied to both bodies
 *     (Newton's third law);
 *   - contact history stored with the pair (structure of arrays) and carried across rebuilds
 *     by partner id (the role of LAMMPS' fix neigh/history);
 *   - structure of arrays for particles, no allocation inside the time loop (the pair buffers
 *     grow, if ever, only at a rebuild), one thread.
 *
 * Physics (dem_jax/simulate.py, dem_jax/contacts.py, dem_jax/creep.py, shared/docs/creep-model.md):
 *   kick-drift-kick velocity Verlet for translation and rotation; forces at (x^{n+1}, v^{n+1/2});
 *   normal:  du_n = overlap^{n+1} - overlap^n  (a new contact starts with zero previous overlap);
 *            trapezoid recurrence eq. (16)/(5) for the element force f_n; applied force
 *            max(f_n, 0) along -n on i (n from i to j); the element state is kept as computed;
 *   shear:   du_t = v_t^{n+1/2} dt, v_t the tangential velocity of j's surface relative to i's
 *            at the contact point (lever arms r - overlap/2 along +-n); before the step the
 *            stored shear force and Kelvin displacement vectors are projected onto the current
 *            contact plane and rescaled to their previous length; trapezoid recurrence on the
 *            vector element force f_t, which is the shear force on i (-f_t on j);
 *            Coulomb cap |f_t| <= mu max(f_n, 0): the element force is scaled onto the cap
 *            (Kelvin displacements kept);
 *   loss:    a pair with overlap <= 0 has all of its state reset to zero.
 *
 * Usage:
 *   lattice_dem INPUT STEPS [DUMP]
 * INPUT is written by benchmarks/bench_reference.py (write_input); DUMP, if given, receives
 * the final state (format below).  Prints one JSON line with the keys of `dem-jax bench`.
 *
 * Input (little endian): char magic[8] = "LDEMIN01"; int64 P, nk;
 *   double box[3], dt, skin, mu;
 *   double normal: k_maxwell, c_maxwell, k_kelvin[nk], c_kelvin[nk];  shear: the same;
 *   double pos[P][3], vel[P][3], omega[P][3], radius[P], mass[P], inertia[P].
 * Dump: char magic[8] = "LDEMOUT1"; int64 P, pairs_listed;
 *   double pos[P][3], vel[P][3], omega[P][3];
 *   per listed pair: int64 i, j; double delta, f_n (element, not clamped), f_t[3].
 *
 * Build: gcc -O3 -march=native -DNK=2 lattice_dem.c -o lattice_dem -lm
 * (NK, the number of Kelvin units, is a compile-time constant and must match the input).
 * Vectorised pair pass (not LAMMPS-style; NK = 2 only):
 *        gcc -O3 -march=native -fno-math-errno -fopenmp-simd -DSIMD_PAIRS -DNK=2 ...
 */

#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#ifndef NK
#define NK 2
#endif
#ifdef SIMD_PAIRS
#define PAIR_PASS "simd"
#else
#define PAIR_PASS "scalar"
#endif

/* ------------------------------------------------------------------------ utilities */

static void die(const char *msg) {
    fprintf(stderr, "lattice_dem: %s\n", msg);
    exit(2);
}

static void *xmalloc(size_t n) {
    void *p = malloc(n ? n : 1);
    if (!p) die("out of memory");
    return p;
}

static void *xcalloc(size_t n, size_t size) {
    void *p = calloc(n ? n : 1, size);
    if (!p) die("out of memory");
    return p;
}

static double now(clockid_t clk) {
    struct timespec ts;
    clock_gettime(clk, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* ------------------------------------------------------------------------ contact law */

/* Trapezoid coefficients, written as dem_jax.creep.trapezoid_coefficients computes them:
 * f' = inv_c (du - sum g u_K - d f);  u_K' = a u_K + h (f' + f). */
typedef struct {
    double inv_c, d;
    double g[NK], a[NK], h[NK];
} Coeffs;

static Coeffs trapezoid_coefficients(double km, double cm, const double *kk, const double *ck,
                                     double dt) {
    Coeffs c;
    double s = 0.0;
    for (int i = 0; i < NK; i++) {
        double denom = 2.0 * ck[i] + dt * kk[i];
        c.h[i] = dt / denom;
        c.a[i] = (2.0 * ck[i] - dt * kk[i]) / denom;
        c.g[i] = -2.0 * kk[i] * c.h[i];
        s += c.h[i];
    }
    double c_big = s + 1.0 / km + 0.5 * dt / cm;
    c.d = s - 1.0 / km + 0.5 * dt / cm;
    c.inv_c = 1.0 / c_big;
    return c;
}

/* ------------------------------------------------------------------------ data */

/* Particles, structure of arrays. */
typedef struct {
    int64_t n;
    double *x, *y, *z;       /* position, wrapped into [0, L) */
    double *vx, *vy, *vz;    /* velocity */
    double *wx, *wy, *wz;    /* angular velocity */
    double *fx, *fy, *fz;    /* force of the last step */
    double *tx, *ty, *tz;    /* torque of the last step */
    double *rad, *inv_m, *inv_i;
    double *rx, *ry, *rz;    /* positions at the last neighbour build */
} Particles;

/* Half neighbour list in CSR form with the contact history of every listed pair
 * (structure of arrays, indexed by pair). */
typedef struct {
    int64_t cap;   /* allocated pairs */
    int64_t npair; /* listed pairs */
    int64_t *first; /* (n+1): pairs of owner i are first[i] .. first[i+1]-1 */
    int32_t *j;     /* partner (> owner) */
    int32_t *own;   /* owner of each pair */
    double *s_f[8]; /* scratch of the vectorised pass: F (3), n x f_t (3), arms i, j */
    double *delta;  /* previous overlap */
    double *fn;     /* normal element force */
    double *ukn[NK];
    double *ftx, *fty, *ftz; /* shear element force (= shear force on the owner) */
    double *ukx[NK], *uky[NK], *ukz[NK];
} PairList;

static void pairs_alloc(PairList *pl, int64_t n, int64_t cap) {
    pl->cap = cap;
    pl->npair = 0;
    pl->first = xcalloc((size_t)n + 1, sizeof(int64_t));
    pl->j = xmalloc((size_t)cap * sizeof(int32_t));
    pl->own = xmalloc((size_t)cap * sizeof(int32_t));
    for (int q = 0; q < 8; q++) pl->s_f[q] = xmalloc((size_t)cap * sizeof(double));
    pl->delta = xmalloc((size_t)cap * sizeof(double));
    pl->fn = xmalloc((size_t)cap * sizeof(double));
    pl->ftx = xmalloc((size_t)cap * sizeof(double));
    pl->fty = xmalloc((size_t)cap * sizeof(double));
    pl->ftz = xmalloc((size_t)cap * sizeof(double));
    for (int u = 0; u < NK; u++) {
        pl->ukn[u] = xmalloc((size_t)cap * sizeof(double));
        pl->ukx[u] = xmalloc((size_t)cap * sizeof(double));
        pl->uky[u] = xmalloc((size_t)cap * sizeof(double));
        pl->ukz[u] = xmalloc((size_t)cap * sizeof(double));
    }
}

static void *xrealloc(void *p, size_t n) {
    void *q = realloc(p, n);
    if (!q) die("out of memory");
    return q;
}

static void pairs_grow(PairList *pl, int64_t cap) {
    size_t nd = (size_t)cap * sizeof(double);
    pl->cap = cap;
    pl->j = xrealloc(pl->j, (size_t)cap * sizeof(int32_t));
    pl->own = xrealloc(pl->own, (size_t)cap * sizeof(int32_t));
    for (int q = 0; q < 8; q++) pl->s_f[q] = xrealloc(pl->s_f[q], nd);
    pl->delta = xrealloc(pl->delta, nd);
    pl->fn = xrealloc(pl->fn, nd);
    pl->ftx = xrealloc(pl->ftx, nd);
    pl->fty = xrealloc(pl->fty, nd);
    pl->ftz = xrealloc(pl->ftz, nd);
    for (int u = 0; u < NK; u++) {
        pl->ukn[u] = xrealloc(pl->ukn[u], nd);
        pl->ukx[u] = xrealloc(pl->ukx[u], nd);
        pl->uky[u] = xrealloc(pl->uky[u], nd);
        pl->ukz[u] = xrealloc(pl->ukz[u], nd);
    }
}

static void pair_clear(PairList *pl, int64_t k) {
    pl->delta[k] = 0.0;
    pl->fn[k] = 0.0;
    pl->ftx[k] = pl->fty[k] = pl->ftz[k] = 0.0;
    for (int u = 0; u < NK; u++) pl->ukn[u][k] = pl->ukx[u][k] = pl->uky[u][k] = pl->ukz[u][k] = 0.0;
}

static void pair_copy(PairList *dst, int64_t kd, const PairList *src, int64_t ks) {
    dst->delta[kd] = src->delta[ks];
    dst->fn[kd] = src->fn[ks];
    dst->ftx[kd] = src->ftx[ks];
    dst->fty[kd] = src->fty[ks];
    dst->ftz[kd] = src->ftz[ks];
    for (int u = 0; u < NK; u++) {
        dst->ukn[u][kd] = src->ukn[u][ks];
        dst->ukx[u][kd] = src->ukx[u][ks];
        dst->uky[u][kd] = src->uky[u][ks];
        dst->ukz[u][kd] = src->ukz[u][ks];
    }
}

/* The cell grid of the neighbour build (counting sort of particles into cells). */
typedef struct {
    int nc[3];
    int64_t ncell;
    double inv_side[3];
    int64_t *start; /* (ncell+1) */
    int64_t *fill;  /* (ncell) */
    int32_t *sorted;
    int64_t *cell;  /* cell of each particle */
    int nstencil;
    int64_t (*stencil)[3]; /* offsets, unique after periodic folding for small grids */
} Grid;

typedef struct {
    double L[3], invL[3];
    double dt, skin, mu;
    Coeffs cn, ct;
} Scene;

/* ------------------------------------------------------------------------ geometry */

/* Minimum image of one component: d - L rint(d / L) (rint: round half to even, as jnp.round). */
static inline double min_image(double d, double L, double invL) { return d - L * rint(d * invL); }

/* Fold into [0, L), as dem_jax.space.wrap_fn. */
static inline double wrap(double x, double L, double invL) {
    double y = x - L * floor(x * invL);
    if (y < 0.0) y += L;
    if (y >= L) y -= L;
    return y;
}

static void grid_init(Grid *g, const Scene *sc, double cell_min, int64_t n) {
    for (int a = 0; a < 3; a++) {
        int m = (int)floor(sc->L[a] / cell_min);
        if (m < 1) m = 1;
        if (m > 1024) m = 1024;
        g->nc[a] = m;
        g->inv_side[a] = (double)m / sc->L[a];
    }
    g->ncell = (int64_t)g->nc[0] * g->nc[1] * g->nc[2];
    g->start = xcalloc((size_t)g->ncell + 1, sizeof(int64_t));
    g->fill = xcalloc((size_t)g->ncell, sizeof(int64_t));
    g->sorted = xmalloc((size_t)n * sizeof(int32_t));
    g->cell = xmalloc((size_t)n * sizeof(int64_t));
    /* stencil: the 27 neighbouring cells, offsets folded so that each distinct cell appears
     * once even when an axis has fewer than 3 cells */
    g->stencil = xmalloc(27 * sizeof *g->stencil);
    g->nstencil = 0;
    int lo[3], hi[3];
    for (int a = 0; a < 3; a++) {
        lo[a] = g->nc[a] >= 3 ? -1 : 0;
        hi[a] = g->nc[a] >= 3 ? 1 : g->nc[a] - 1;
    }
    for (int a = lo[0]; a <= hi[0]; a++)
        for (int b = lo[1]; b <= hi[1]; b++)
            for (int c = lo[2]; c <= hi[2]; c++) {
                g->stencil[g->nstencil][0] = a;
                g->stencil[g->nstencil][1] = b;
                g->stencil[g->nstencil][2] = c;
                g->nstencil++;
            }
}

static inline int64_t cell_coord(double x, double inv_side, int m) {
    int64_t c = (int64_t)floor(x * inv_side);
    if (c < 0) c = 0;
    if (c >= m) c = m - 1;
    return c;
}

/* Build the half list into `dst`, carrying the history of pairs present in `src` by partner id.
 * Also records the reference positions of the displacement criterion. */
static void build_pairs(const Scene *sc, Particles *p, Grid *g, PairList *dst, const PairList *src,
                        int have_src) {
    const int64_t n = p->n;
    /* bin */
    memset(g->start, 0, ((size_t)g->ncell + 1) * sizeof(int64_t));
    for (int64_t i = 0; i < n; i++) {
        int64_t cx = cell_coord(p->x[i], g->inv_side[0], g->nc[0]);
        int64_t cy = cell_coord(p->y[i], g->inv_side[1], g->nc[1]);
        int64_t cz = cell_coord(p->z[i], g->inv_side[2], g->nc[2]);
        int64_t c = (cx * g->nc[1] + cy) * g->nc[2] + cz;
        g->cell[i] = c;
        g->start[c + 1]++;
    }
    for (int64_t c = 0; c < g->ncell; c++) g->start[c + 1] += g->start[c];
    memcpy(g->fill, g->start, (size_t)g->ncell * sizeof(int64_t));
    for (int64_t i = 0; i < n; i++) g->sorted[g->fill[g->cell[i]]++] = (int32_t)i;

    const double pad = sc->skin;
    int64_t k = 0;
    for (int64_t i = 0; i < n; i++) {
        dst->first[i] = k;
        const int64_t c = g->cell[i];
        const int64_t cz = c % g->nc[2], cy = (c / g->nc[2]) % g->nc[1], cx = c / (g->nc[2] * g->nc[1]);
        const double xi = p->x[i], yi = p->y[i], zi = p->z[i], ri = p->rad[i];
        for (int s = 0; s < g->nstencil; s++) {
            int64_t ax = (cx + g->stencil[s][0] + g->nc[0]) % g->nc[0];
            int64_t ay = (cy + g->stencil[s][1] + g->nc[1]) % g->nc[1];
            int64_t az = (cz + g->stencil[s][2] + g->nc[2]) % g->nc[2];
            int64_t cc = (ax * g->nc[1] + ay) * g->nc[2] + az;
            for (int64_t q = g->start[cc]; q < g->start[cc + 1]; q++) {
                const int32_t j = g->sorted[q];
                if (j <= i) continue; /* half list: the pair is owned by its lower index */
                double dx = min_image(p->x[j] - xi, sc->L[0], sc->invL[0]);
                double dy = min_image(p->y[j] - yi, sc->L[1], sc->invL[1]);
                double dz = min_image(p->z[j] - zi, sc->L[2], sc->invL[2]);
                double cut = ri + p->rad[j] + pad;
                if (dx * dx + dy * dy + dz * dz >= cut * cut) continue;
                if (k >= dst->cap) pairs_grow(dst, 2 * dst->cap + 1024);
                dst->j[k] = j;
                dst->own[k] = (int32_t)i;
                int found = 0;
                if (have_src) {
                    for (int64_t m = src->first[i]; m < src->first[i + 1]; m++) {
                        if (src->j[m] == j) {
                            pair_copy(dst, k, src, m);
                            found = 1;
                            break;
                        }
                    }
                }
                if (!found) pair_clear(dst, k);
                k++;
            }
        }
    }
    dst->first[n] = k;
    dst->npair = k;
    for (int64_t i = 0; i < n; i++) {
        p->rx[i] = p->x[i];
        p->ry[i] = p->y[i];
        p->rz[i] = p->z[i];
    }
}

/* ------------------------------------------------------------------------ force loop */

/* Forces and torques at the current positions and half-step velocities (vx.., wx.. hold
 * v^{n+1/2}, w^{n+1/2}); advances every listed pair's contact state by one step. */
/* Event counters of the contact rules (summed over steps and pairs). */
typedef struct {
    long long losses;  /* a contact with history dropped (overlap <= 0) */
    long long tension; /* active contacts whose element force f_n < 0 (applied 0) */
    long long slips;   /* active contacts on the Coulomb cap */
} Events;

__attribute__((unused)) static void compute_forces(const Scene *sc, Particles *restrict p,
                                                   PairList *restrict pl, Events *restrict ev) {
    const int64_t n = p->n;
    const double Lx = sc->L[0], Ly = sc->L[1], Lz = sc->L[2];
    const double iLx = sc->invL[0], iLy = sc->invL[1], iLz = sc->invL[2];
    const double dt = sc->dt, mu = sc->mu;
    const Coeffs cn = sc->cn, ct = sc->ct;
    double *restrict fx = p->fx, *restrict fy = p->fy, *restrict fz = p->fz;
    double *restrict tx = p->tx, *restrict ty = p->ty, *restrict tz = p->tz;
    const double *restrict x = p->x, *restrict y = p->y, *restrict z = p->z;
    const double *restrict vx = p->vx, *restrict vy = p->vy, *restrict vz = p->vz;
    const double *restrict wx = p->wx, *restrict wy = p->wy, *restrict wz = p->wz;
    const double *restrict rad = p->rad;
    const int32_t *restrict pj = pl->j;
    double *restrict h_delta = pl->delta, *restrict h_fn = pl->fn;
    double *restrict h_ftx = pl->ftx, *restrict h_fty = pl->fty, *restrict h_ftz = pl->ftz;

    memset(fx, 0, (size_t)n * sizeof(double));
    memset(fy, 0, (size_t)n * sizeof(double));
    memset(fz, 0, (size_t)n * sizeof(double));
    memset(tx, 0, (size_t)n * sizeof(double));
    memset(ty, 0, (size_t)n * sizeof(double));
    memset(tz, 0, (size_t)n * sizeof(double));

    for (int64_t i = 0; i < n; i++) {
        const double xi = x[i], yi = y[i], zi = z[i], ri = rad[i];
        const double vxi = vx[i], vyi = vy[i], vzi = vz[i];
        const double wxi = wx[i], wyi = wy[i], wzi = wz[i];
        double fxi = 0.0, fyi = 0.0, fzi = 0.0, txi = 0.0, tyi = 0.0, tzi = 0.0;
        const int64_t k1 = pl->first[i + 1];
        for (int64_t k = pl->first[i]; k < k1; k++) {
            const int32_t j = pj[k];
            const double dx = min_image(x[j] - xi, Lx, iLx);
            const double dy = min_image(y[j] - yi, Ly, iLy);
            const double dz = min_image(z[j] - zi, Lz, iLz);
            const double d2 = dx * dx + dy * dy + dz * dz;
            const double rj = rad[j];
            const double dist = sqrt(d2);
            const double ov = (ri + rj) - dist;
            if (!(d2 > 0.0) || !(ov > 0.0)) {
                /* no contact: drop the history. An active contact stores delta = overlap > 0,
                 * so delta == 0 means the state is already at rest. */
                if (h_delta[k] != 0.0) {
                    pair_clear(pl, k);
                    ev->losses++;
                }
                continue;
            }
            const double inv_d = 1.0 / dist;
            const double nx = dx * inv_d, ny = dy * inv_d, nz = dz * inv_d;

            /* normal creep element, eqs. (16), (5) */
            const double du_n = ov - h_delta[k];
            const double f0 = h_fn[k];
            double rhs = du_n - cn.d * f0;
            for (int u = 0; u < NK; u++) rhs += -cn.g[u] * pl->ukn[u][k];
            const double f1 = cn.inv_c * rhs;
            for (int u = 0; u < NK; u++) pl->ukn[u][k] = cn.a[u] * pl->ukn[u][k] + cn.h[u] * (f1 + f0);
            h_fn[k] = f1;
            h_delta[k] = ov;
            const double fapp = f1 > 0.0 ? f1 : 0.0; /* a contact never pulls */
            if (f1 < 0.0) ev->tension++;

            /* relative velocity of j's surface w.r.t. i's at the contact point */
            const double ai = ri - 0.5 * ov, aj = rj - 0.5 * ov; /* lever arms along +-n */
            const double aix = ai * nx, aiy = ai * ny, aiz = ai * nz;
            const double ajx = aj * nx, ajy = aj * ny, ajz = aj * nz;
            const double wxj = wx[j], wyj = wy[j], wzj = wz[j];
            double vrx = vx[j] - vxi, vry = vy[j] - vyi, vrz = vz[j] - vzi;
            vrx = vrx - (wyi * aiz - wzi * aiy) - (wyj * ajz - wzj * ajy);
            vry = vry - (wzi * aix - wxi * aiz) - (wzj * ajx - wxj * ajz);
            vrz = vrz - (wxi * aiy - wyi * aix) - (wxj * ajy - wyj * ajx);
            const double vn = vrx * nx + vry * ny + vrz * nz;
            const double dux = (vrx - vn * nx) * dt, duy = (vry - vn * ny) * dt,
                         duz = (vrz - vn * nz) * dt;

            /* rotate the shear history onto the current contact plane, keeping magnitudes */
            double gx = h_ftx[k], gy = h_fty[k], gz = h_ftz[k];
            {
                const double old2 = gx * gx + gy * gy + gz * gz;
                if (old2 > 0.0) {
                    const double s = gx * nx + gy * ny + gz * nz;
                    gx -= s * nx;
                    gy -= s * ny;
                    gz -= s * nz;
                    const double new2 = gx * gx + gy * gy + gz * gz;
                    const double sc_ = new2 > 0.0 ? sqrt(old2 / new2) : 0.0;
                    gx *= sc_;
                    gy *= sc_;
                    gz *= sc_;
                }
            }
            double ux[NK], uy[NK], uz[NK];
            for (int u = 0; u < NK; u++) {
                double qx = pl->ukx[u][k], qy = pl->uky[u][k], qz = pl->ukz[u][k];
                const double old2 = qx * qx + qy * qy + qz * qz;
                if (old2 > 0.0) {
                    const double s = qx * nx + qy * ny + qz * nz;
                    qx -= s * nx;
                    qy -= s * ny;
                    qz -= s * nz;
                    const double new2 = qx * qx + qy * qy + qz * qz;
                    const double sc_ = new2 > 0.0 ? sqrt(old2 / new2) : 0.0;
                    qx *= sc_;
                    qy *= sc_;
                    qz *= sc_;
                }
                ux[u] = qx;
                uy[u] = qy;
                uz[u] = qz;
            }

            /* shear creep element on the vector element force */
            double rx = dux - ct.d * gx, ry = duy - ct.d * gy, rz = duz - ct.d * gz;
            for (int u = 0; u < NK; u++) {
                rx += -ct.g[u] * ux[u];
                ry += -ct.g[u] * uy[u];
                rz += -ct.g[u] * uz[u];
            }
            double ftx = ct.inv_c * rx, fty = ct.inv_c * ry, ftz = ct.inv_c * rz;
            for (int u = 0; u < NK; u++) {
                pl->ukx[u][k] = ct.a[u] * ux[u] + ct.h[u] * (ftx + gx);
                pl->uky[u][k] = ct.a[u] * uy[u] + ct.h[u] * (fty + gy);
                pl->ukz[u][k] = ct.a[u] * uz[u] + ct.h[u] * (ftz + gz);
            }
            /* Coulomb cap: slip scales the element force onto the cap, Kelvin state kept */
            const double cap = mu * fapp;
            const double mag2 = ftx * ftx + fty * fty + ftz * ftz;
            if (mag2 > cap * cap) {
                const double s = cap / sqrt(mag2);
                ev->slips++;
                ftx *= s;
                fty *= s;
                ftz *= s;
            }
            h_ftx[k] = ftx;
            h_fty[k] = fty;
            h_ftz[k] = ftz;

            /* force on i: -f_n n + f_t;  on j: the opposite */
            const double Fx = ftx - fapp * nx, Fy = fty - fapp * ny, Fz = ftz - fapp * nz;
            fxi += Fx;
            fyi += Fy;
            fzi += Fz;
            fx[j] -= Fx;
            fy[j] -= Fy;
            fz[j] -= Fz;
            /* torques: arm_i x f_t on i;  (r_j - ov/2) n x f_t on j */
            const double cx = ny * ftz - nz * fty, cy = nz * ftx - nx * ftz, cz = nx * fty - ny * ftx;
            txi += ai * cx;
            tyi += ai * cy;
            tzi += ai * cz;
            tx[j] += aj * cx;
            ty[j] += aj * cy;
            tz[j] += aj * cz;
        }
        fx[i] += fxi;
        fy[i] += fyi;
        fz[i] += fzi;
        tx[i] += txi;
        ty[i] += tyi;
        tz[i] += tzi;
    }
}

#ifdef SIMD_PAIRS
#if NK != 2
#error "SIMD_PAIRS is written out for NK = 2 Kelvin units"
#endif
/* Vectorised variant (-DSIMD_PAIRS -fopenmp-simd -fno-math-errno): the same arithmetic as
 * compute_forces, in two passes. Pass 1 runs over all listed pairs as one SIMD loop (gathers of
 * the particle data, branch-free selects for the contact rules; an inactive pair's state is
 * multiplied by 0, i.e. reset) and stores each pair's force and torque factors; pass 2 scatters
 * them onto both particles (scalar). Beyond what LAMMPS' granular pair styles do; reported as
 * a separate build. */
static void compute_forces_simd(const Scene *sc, Particles *restrict p, PairList *restrict pl,
                                Events *restrict ev) {
    const int64_t n = p->n, m = pl->npair;
    const double Lx = sc->L[0], Ly = sc->L[1], Lz = sc->L[2];
    const double iLx = sc->invL[0], iLy = sc->invL[1], iLz = sc->invL[2];
    const double dt = sc->dt, mu = sc->mu;
    const Coeffs cn = sc->cn, ct = sc->ct;
    const double *restrict x = p->x, *restrict y = p->y, *restrict z = p->z;
    const double *restrict vx = p->vx, *restrict vy = p->vy, *restrict vz = p->vz;
    const double *restrict wx = p->wx, *restrict wy = p->wy, *restrict wz = p->wz;
    const double *restrict rad = p->rad;
    const int32_t *restrict pj = pl->j, *restrict pi = pl->own;
    double *restrict h_delta = pl->delta, *restrict h_fn = pl->fn;
    double *restrict h_ftx = pl->ftx, *restrict h_fty = pl->fty, *restrict h_ftz = pl->ftz;
    double *restrict un0 = pl->ukn[0], *restrict un1 = pl->ukn[1];
    double *restrict ux0 = pl->ukx[0], *restrict uy0 = pl->uky[0], *restrict uz0 = pl->ukz[0];
    double *restrict ux1 = pl->ukx[1], *restrict uy1 = pl->uky[1], *restrict uz1 = pl->ukz[1];
    double *restrict oFx = pl->s_f[0], *restrict oFy = pl->s_f[1], *restrict oFz = pl->s_f[2];
    double *restrict ocx = pl->s_f[3], *restrict ocy = pl->s_f[4], *restrict ocz = pl->s_f[5];
    double *restrict oai = pl->s_f[6], *restrict oaj = pl->s_f[7];
    long long losses = 0, tension = 0, slips = 0;
#pragma omp simd reduction(+ : losses, tension, slips)
    for (int64_t k = 0; k < m; k++) {
        const int32_t i = pi[k], j = pj[k];
        const double dx = min_image(x[j] - x[i], Lx, iLx);
        const double dy = min_image(y[j] - y[i], Ly, iLy);
        const double dz = min_image(z[j] - z[i], Lz, iLz);
        const double d2 = dx * dx + dy * dy + dz * dz;
        const double ri = rad[i], rj = rad[j];
        const double d2s = d2 > 0.0 ? d2 : 1.0;
        const double dist = sqrt(d2s);
        const double ov = (ri + rj) - dist;
        const int act = (d2 > 0.0) & (ov > 0.0);
        losses += (!act) & (h_delta[k] != 0.0);
        const double keep = act ? 1.0 : 0.0;
        const double inv_d = 1.0 / dist;
        const double nx = dx * inv_d, ny = dy * inv_d, nz = dz * inv_d;
        const double f0 = keep * h_fn[k], d0 = keep * h_delta[k];
        const double n0 = keep * un0[k], n1 = keep * un1[k];
        const double du_n = ov - d0;
        const double rhs = ((du_n - cn.d * f0) + (-cn.g[0] * n0)) + (-cn.g[1] * n1);
        const double f1 = cn.inv_c * rhs;
        un0[k] = keep * (cn.a[0] * n0 + cn.h[0] * (f1 + f0));
        un1[k] = keep * (cn.a[1] * n1 + cn.h[1] * (f1 + f0));
        h_fn[k] = keep * f1;
        h_delta[k] = keep * ov;
        const double fapp = act && f1 > 0.0 ? f1 : 0.0;
        tension += act & (f1 < 0.0);
        const double ai = ri - 0.5 * ov, aj = rj - 0.5 * ov;
        const double aix = ai * nx, aiy = ai * ny, aiz = ai * nz;
        const double ajx = aj * nx, ajy = aj * ny, ajz = aj * nz;
        const double wxi = wx[i], wyi = wy[i], wzi = wz[i];
        const double wxj = wx[j], wyj = wy[j], wzj = wz[j];
        double vrx = vx[j] - vx[i], vry = vy[j] - vy[i], vrz = vz[j] - vz[i];
        vrx = vrx - (wyi * aiz - wzi * aiy) - (wyj * ajz - wzj * ajy);
        vry = vry - (wzi * aix - wxi * aiz) - (wzj * ajx - wxj * ajz);
        vrz = vrz - (wxi * aiy - wyi * aix) - (wxj * ajy - wyj * ajx);
        const double vn = vrx * nx + vry * ny + vrz * nz;
        const double dux = (vrx - vn * nx) * dt, duy = (vry - vn * ny) * dt, duz = (vrz - vn * nz) * dt;
#define TO_PLANE(X, Y, Z)                                                        \
    do {                                                                         \
        const double o2 = X * X + Y * Y + Z * Z;                                 \
        const double s_ = X * nx + Y * ny + Z * nz;                              \
        X -= s_ * nx;                                                            \
        Y -= s_ * ny;                                                            \
        Z -= s_ * nz;                                                            \
        const double n2 = X * X + Y * Y + Z * Z;                                 \
        const int ok_ = (n2 > 0.0) & (o2 > 0.0);                                 \
        const double sc_ = ok_ ? sqrt(o2 / (ok_ ? n2 : 1.0)) : 0.0;              \
        X *= sc_;                                                                \
        Y *= sc_;                                                                \
        Z *= sc_;                                                                \
    } while (0)
        double gx = keep * h_ftx[k], gy = keep * h_fty[k], gz = keep * h_ftz[k];
        double qx0 = keep * ux0[k], qy0 = keep * uy0[k], qz0 = keep * uz0[k];
        double qx1 = keep * ux1[k], qy1 = keep * uy1[k], qz1 = keep * uz1[k];
        TO_PLANE(gx, gy, gz);
        TO_PLANE(qx0, qy0, qz0);
        TO_PLANE(qx1, qy1, qz1);
        double ftx = ct.inv_c * (((dux - ct.d * gx) + (-ct.g[0] * qx0)) + (-ct.g[1] * qx1));
        double fty = ct.inv_c * (((duy - ct.d * gy) + (-ct.g[0] * qy0)) + (-ct.g[1] * qy1));
        double ftz = ct.inv_c * (((duz - ct.d * gz) + (-ct.g[0] * qz0)) + (-ct.g[1] * qz1));
        ux0[k] = keep * (ct.a[0] * qx0 + ct.h[0] * (ftx + gx));
        uy0[k] = keep * (ct.a[0] * qy0 + ct.h[0] * (fty + gy));
        uz0[k] = keep * (ct.a[0] * qz0 + ct.h[0] * (ftz + gz));
        ux1[k] = keep * (ct.a[1] * qx1 + ct.h[1] * (ftx + gx));
        uy1[k] = keep * (ct.a[1] * qy1 + ct.h[1] * (fty + gy));
        uz1[k] = keep * (ct.a[1] * qz1 + ct.h[1] * (ftz + gz));
        const double cap = mu * fapp;
        const double mag2 = ftx * ftx + fty * fty + ftz * ftz;
        const int slip = mag2 > cap * cap;
        slips += act & slip;
        const double s = slip ? cap / sqrt(slip ? mag2 : 1.0) : 1.0;
        ftx *= keep * s;
        fty *= keep * s;
        ftz *= keep * s;
        h_ftx[k] = ftx;
        h_fty[k] = fty;
        h_ftz[k] = ftz;
        oFx[k] = ftx - fapp * nx;
        oFy[k] = fty - fapp * ny;
        oFz[k] = ftz - fapp * nz;
        ocx[k] = ny * ftz - nz * fty;
        ocy[k] = nz * ftx - nx * ftz;
        ocz[k] = nx * fty - ny * ftx;
        oai[k] = ai;
        oaj[k] = aj;
    }
    ev->losses += losses;
    ev->tension += tension;
    ev->slips += slips;
    double *restrict fx = p->fx, *restrict fy = p->fy, *restrict fz = p->fz;
    double *restrict tx = p->tx, *restrict ty = p->ty, *restrict tz = p->tz;
    memset(fx, 0, (size_t)n * sizeof(double));
    memset(fy, 0, (size_t)n * sizeof(double));
    memset(fz, 0, (size_t)n * sizeof(double));
    memset(tx, 0, (size_t)n * sizeof(double));
    memset(ty, 0, (size_t)n * sizeof(double));
    memset(tz, 0, (size_t)n * sizeof(double));
    for (int64_t k = 0; k < m; k++) {
        const int32_t i = pi[k], j = pj[k];
        fx[i] += oFx[k];
        fy[i] += oFy[k];
        fz[i] += oFz[k];
        fx[j] -= oFx[k];
        fy[j] -= oFy[k];
        fz[j] -= oFz[k];
        tx[i] += oai[k] * ocx[k];
        ty[i] += oai[k] * ocy[k];
        tz[i] += oai[k] * ocz[k];
        tx[j] += oaj[k] * ocx[k];
        ty[j] += oaj[k] * ocy[k];
        tz[j] += oaj[k] * ocz[k];
    }
}
#endif /* SIMD_PAIRS */

/* ------------------------------------------------------------------------ input */

static void read_exact(FILE *f, void *buf, size_t n, const char *what) {
    if (fread(buf, 1, n, f) != n) {
        fprintf(stderr, "lattice_dem: input truncated while reading %s\n", what);
        exit(2);
    }
}

static double *read_doubles(FILE *f, int64_t n, const char *what) {
    double *a = xmalloc((size_t)n * sizeof(double));
    read_exact(f, a, (size_t)n * sizeof(double), what);
    return a;
}

static void check_positive(double v, const char *what) {
    if (!(v > 0.0) || !isfinite(v)) {
        fprintf(stderr, "lattice_dem: %s must be finite and > 0, got %g\n", what, v);
        exit(2);
    }
}

static void read_law(FILE *f, double *km, double *cm, double *kk, double *ck, const char *name) {
    double b[2 + 2 * NK];
    read_exact(f, b, sizeof b, name);
    *km = b[0];
    *cm = b[1];
    for (int u = 0; u < NK; u++) {
        kk[u] = b[2 + u];
        ck[u] = b[2 + NK + u];
        check_positive(kk[u], "k_kelvin");
        check_positive(ck[u], "c_kelvin");
    }
    check_positive(*km, "k_maxwell");
    check_positive(*cm, "c_maxwell");
}

static void deinterleave(const double *a, int64_t n, double *x, double *y, double *z) {
    for (int64_t i = 0; i < n; i++) {
        x[i] = a[3 * i];
        y[i] = a[3 * i + 1];
        z[i] = a[3 * i + 2];
    }
}

static double *column(int64_t n) { return xcalloc((size_t)n, sizeof(double)); }

static void read_input(const char *path, Scene *sc, Particles *p) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "lattice_dem: cannot open input %s\n", path);
        exit(2);
    }
    char magic[8];
    read_exact(f, magic, 8, "magic");
    if (memcmp(magic, "LDEMIN01", 8) != 0) die("input: bad magic (not written by bench_reference.py?)");
    int64_t hdr[2];
    read_exact(f, hdr, sizeof hdr, "header");
    const int64_t n = hdr[0];
    if (n < 2 || n > INT32_MAX) die("input: particle count out of range");
    if (hdr[1] != NK) {
        fprintf(stderr, "lattice_dem: input has %lld Kelvin units, this binary was built with NK=%d\n",
                (long long)hdr[1], NK);
        exit(2);
    }
    double g[6];
    read_exact(f, g, sizeof g, "scene");
    for (int a = 0; a < 3; a++) {
        check_positive(g[a], "box side");
        sc->L[a] = g[a];
        sc->invL[a] = 1.0 / g[a];
    }
    sc->dt = g[3];
    sc->skin = g[4];
    sc->mu = g[5];
    check_positive(sc->dt, "dt");
    if (!(sc->skin >= 0.0)) die("input: skin must be >= 0");
    if (!(sc->mu >= 0.0)) die("input: mu must be >= 0");
    double km, cm, kk[NK], ck[NK];
    read_law(f, &km, &cm, kk, ck, "normal law");
    sc->cn = trapezoid_coefficients(km, cm, kk, ck, sc->dt);
    read_law(f, &km, &cm, kk, ck, "shear law");
    sc->ct = trapezoid_coefficients(km, cm, kk, ck, sc->dt);

    p->n = n;
    double *pos = read_doubles(f, 3 * n, "positions");
    double *vel = read_doubles(f, 3 * n, "velocities");
    double *omg = read_doubles(f, 3 * n, "angular velocities");
    double *rad = read_doubles(f, n, "radii");
    double *mass = read_doubles(f, n, "masses");
    double *inert = read_doubles(f, n, "moments of inertia");
    if (fgetc(f) != EOF) die("input: trailing bytes (format mismatch)");
    fclose(f);

    p->x = column(n), p->y = column(n), p->z = column(n);
    p->vx = column(n), p->vy = column(n), p->vz = column(n);
    p->wx = column(n), p->wy = column(n), p->wz = column(n);
    p->fx = column(n), p->fy = column(n), p->fz = column(n);
    p->tx = column(n), p->ty = column(n), p->tz = column(n);
    p->rx = column(n), p->ry = column(n), p->rz = column(n);
    p->inv_m = column(n), p->inv_i = column(n);
    p->rad = rad;
    deinterleave(pos, n, p->x, p->y, p->z);
    deinterleave(vel, n, p->vx, p->vy, p->vz);
    deinterleave(omg, n, p->wx, p->wy, p->wz);
    for (int64_t i = 0; i < n; i++) {
        check_positive(rad[i], "radius");
        check_positive(mass[i], "mass");
        check_positive(inert[i], "moment of inertia");
        p->inv_m[i] = 1.0 / mass[i];
        p->inv_i[i] = 1.0 / inert[i];
        p->x[i] = wrap(p->x[i], sc->L[0], sc->invL[0]);
        p->y[i] = wrap(p->y[i], sc->L[1], sc->invL[1]);
        p->z[i] = wrap(p->z[i], sc->L[2], sc->invL[2]);
    }
    free(pos), free(vel), free(omg), free(mass), free(inert);
}

static void write_dump(const char *path, const Particles *p, const PairList *pl) {
    FILE *f = fopen(path, "wb");
    if (!f) die("cannot open the dump file");
    fwrite("LDEMOUT1", 1, 8, f);
    int64_t hdr[2] = {p->n, pl->npair};
    fwrite(hdr, sizeof hdr, 1, f);
    const double *cols[3][3] = {{p->x, p->y, p->z}, {p->vx, p->vy, p->vz}, {p->wx, p->wy, p->wz}};
    for (int c = 0; c < 3; c++)
        for (int64_t i = 0; i < p->n; i++) {
            double v[3] = {cols[c][0][i], cols[c][1][i], cols[c][2][i]};
            fwrite(v, sizeof v, 1, f);
        }
    for (int64_t i = 0; i < p->n; i++)
        for (int64_t k = pl->first[i]; k < pl->first[i + 1]; k++) {
            int64_t ij[2] = {i, pl->j[k]};
            double v[5] = {pl->delta[k], pl->fn[k], pl->ftx[k], pl->fty[k], pl->ftz[k]};
            fwrite(ij, sizeof ij, 1, f);
            fwrite(v, sizeof v, 1, f);
        }
    if (fclose(f) != 0) die("writing the dump failed");
}

/* ------------------------------------------------------------------------ main */

int main(int argc, char **argv) {
    if (argc < 3 || argc > 4) {
        fprintf(stderr, "usage: %s INPUT STEPS [DUMP]\n", argv[0]);
        return 2;
    }
    char *end;
    long long steps = strtoll(argv[2], &end, 10);
    if (*end != '\0' || steps < 0) die("STEPS must be an integer >= 0");

    Scene sc;
    Particles p;
    read_input(argv[1], &sc, &p);
    const int64_t n = p.n;

    double r_max = 0.0;
    for (int64_t i = 0; i < n; i++) r_max = p.rad[i] > r_max ? p.rad[i] : r_max;
    const double cell_min = 2.0 * r_max + sc.skin;
    for (int a = 0; a < 3; a++)
        if (sc.L[a] < 2.0 * cell_min) die("box side below 2 (2 r_max + skin): minimum image not unique");

    Grid grid;
    grid_init(&grid, &sc, cell_min, n);
    PairList lists[2];
    pairs_alloc(&lists[0], n, 8 * n + 1024);
    pairs_alloc(&lists[1], n, 8 * n + 1024);
    int cur = 0;
    /* the list at t = 0: every contact starts at rest with zero previous overlap (built before
     * the timed loop, as LAMMPS' setup and dem_jax's allocate do) */
    build_pairs(&sc, &p, &grid, &lists[cur], NULL, 0);
    long long rebuilds = 0;
    Events ev = {0, 0, 0};

    const double dt = sc.dt, half_dt = 0.5 * sc.dt;
    const double half_skin2 = (0.5 * sc.skin) * (0.5 * sc.skin);
    const double Lx = sc.L[0], Ly = sc.L[1], Lz = sc.L[2];
    const double iLx = sc.invL[0], iLy = sc.invL[1], iLz = sc.invL[2];

    const double t_wall0 = now(CLOCK_MONOTONIC), t_cpu0 = now(CLOCK_PROCESS_CPUTIME_ID);
    for (long long step = 0; step < steps; step++) {
        /* kick (half) and drift; displacement since the last build */
        double moved2 = 0.0;
        for (int64_t i = 0; i < n; i++) {
            const double im = p.inv_m[i], ii = p.inv_i[i];
            const double vx = p.vx[i] + half_dt * (p.fx[i] * im);
            const double vy = p.vy[i] + half_dt * (p.fy[i] * im);
            const double vz = p.vz[i] + half_dt * (p.fz[i] * im);
            p.vx[i] = vx, p.vy[i] = vy, p.vz[i] = vz;
            p.wx[i] += half_dt * p.tx[i] * ii;
            p.wy[i] += half_dt * p.ty[i] * ii;
            p.wz[i] += half_dt * p.tz[i] * ii;
            const double x = wrap(p.x[i] + dt * vx, Lx, iLx);
            const double y = wrap(p.y[i] + dt * vy, Ly, iLy);
            const double z = wrap(p.z[i] + dt * vz, Lz, iLz);
            p.x[i] = x, p.y[i] = y, p.z[i] = z;
            const double ex = min_image(x - p.rx[i], Lx, iLx);
            const double ey = min_image(y - p.ry[i], Ly, iLy);
            const double ez = min_image(z - p.rz[i], Lz, iLz);
            const double m2 = ex * ex + ey * ey + ez * ez;
            moved2 = m2 > moved2 ? m2 : moved2;
        }
        if (moved2 > half_skin2) {
            build_pairs(&sc, &p, &grid, &lists[1 - cur], &lists[cur], 1);
            cur = 1 - cur;
            rebuilds++;
        }
        #ifdef SIMD_PAIRS
        compute_forces_simd(&sc, &p, &lists[cur], &ev);
#else
        compute_forces(&sc, &p, &lists[cur], &ev);
#endif
        /* kick (half) */
        for (int64_t i = 0; i < n; i++) {
            const double im = p.inv_m[i], ii = p.inv_i[i];
            p.vx[i] += half_dt * (p.fx[i] * im);
            p.vy[i] += half_dt * (p.fy[i] * im);
            p.vz[i] += half_dt * (p.fz[i] * im);
            p.wx[i] += half_dt * p.tx[i] * ii;
            p.wy[i] += half_dt * p.ty[i] * ii;
            p.wz[i] += half_dt * p.tz[i] * ii;
        }
    }
    const double seconds = now(CLOCK_MONOTONIC) - t_wall0;
    const double cpu_seconds = now(CLOCK_PROCESS_CPUTIME_ID) - t_cpu0;

    const PairList *pl = &lists[cur];
    int64_t active = 0;
    double fsum = 0.0;
    for (int64_t k = 0; k < pl->npair; k++) {
        if (pl->delta[k] > 0.0) {
            active++;
            fsum += pl->fn[k] > 0.0 ? pl->fn[k] : 0.0;
        }
    }
    const double mean_fn = fsum / (double)(active > 0 ? active : 1);
    const double ps = (double)n * (double)steps;
    printf("{\"particles\": %lld, \"steps\": %lld, \"dtype\": \"float64\", \"scheme\": \"trapezoid\", "
           "\"contacts_mean\": %.17g, \"seconds\": %.9g, \"cpu_seconds\": %.9g, "
           "\"particle_steps_per_s\": %.9g, \"contact_updates_per_s\": %.9g, "
           "\"mean_normal_force_final\": %.17g, \"pairs_listed\": %lld, \"rebuilds\": %lld, "
           "\"losses\": %lld, \"tension\": %lld, \"slips\": %lld, "
           "\"engine\": \"c-reference\", \"pair_pass\": \"%s\", \"nk\": %d}\n",
           (long long)n, steps, 2.0 * (double)active / (double)n, seconds, cpu_seconds,
           seconds > 0 ? ps / seconds : 0.0, seconds > 0 ? (double)active * steps / seconds : 0.0,
           mean_fn, (long long)pl->npair, rebuilds, ev.losses, ev.tension, ev.slips, PAIR_PASS, NK);
    if (argc == 4) write_dump(argv[3], &p, pl);
    return 0;
}
