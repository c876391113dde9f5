/* SQP loop of the D-CBF MPC (companion.safetaxi.mpc.DcbfMpc) in C.
 *
 * The same algorithm as DcbfMpc._sqp, step for step:
 *   - evaluate the CasADi-generated qp function (cost, gradient, X, dX/du, omega, curvature,
 *     violation, constraint rows and bounds) at u with the D-CBF multipliers mu;
 *   - exact Lagrangian Hessian H = JT diag(omega) JT^T + R-part + curvature;
 *   - convexification: Cholesky test; else H + rho * scale * (sum a a^T over the previous
 *     QP's active rows + unit vectors of the active bounds); else Gauss-Newton;
 *   - the QP in the step d solved by a dense dual active-set method (Goldfarb & Idnani,
 *     Math. Programming 27, 1983), started from the previous QP's active set (its
 *     equality-constrained solution, constraints with negative multipliers dropped) or,
 *     without one, from the unconstrained minimum (then J = L^{-T} is only formed once a
 *     constraint is violated), adding violated constraints one at a time;
 *   - convergence tests, l1-merit backtracking line search and multiplier update as in mpc.py;
 *   - the braking-guess retry when the very first QP is infeasible.
 *
 * No allocation per solve, no global state: one handle per solver object. Never aborts;
 * numerical trouble ends the solve with status ERROR.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef int (*casadi_fn)(const double **arg, double **res, long long *iw, double *w, int mem);

enum { ST_OPTIMAL = 0, ST_MAX_ITER = 1, ST_DEADLINE = 2, ST_INFEASIBLE = 3, ST_ERROR = 4 };
enum { QP_OK = 1, QP_INFEASIBLE = -1, QP_ERROR = -2 };

#define BIG 1e30            /* no upper bound (the D-CBF rows) */
#define MAX_CASADI_ARGS 16

typedef struct {
    int n, cap, nc, nv, nx, nr_cap, ncon_cap;
    casadi_fn fqp, fmerit;
    /* settings */
    double tol, accept_step, kkt_tol, feas_tol, rho, qp_tol, dt, beta_max, v_min;
    /* constant data */
    double *lb, *ub, *hess_r, *gn_w;
    /* casadi work */
    double *cw;
    const double *arg[MAX_CASADI_ARGS];
    double *res[MAX_CASADI_ARGS];
    /* qp function outputs */
    double cost, viol, m_cost, m_viol;
    double *grad, *X, *JT, *omega, *curv, *A, *lba, *uba_v;
    /* SQP work */
    double *hess, *hess0, *chol, *wjt, *d, *lam, *lo, *up, *u_try, *mu_qp, *hd, *u_eval;
    signed char *new_active;
    /* QP work */
    double *Jt, *R, *x, *z, *dv, *r, *uact, *np_vec, *ax, *az, *inv_norm, *jg, *y1;
    int *act_idx;            /* active constraint index (0..ncon-1) */
    signed char *act_side;   /* +1 upper, -1 lower, per active position */
    signed char *side_of;    /* per constraint: 0 inactive, +1/-1 active side */
    int qp_iters;
    double prof[8]; /* cumulative seconds (diagnostics): qp eval, Hessian, convexify, QP, line search, total */
} sqp_t;

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int finite_all(const double *v, int len) {
    for (int i = 0; i < len; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* Dot product with four partial sums: breaks the add latency chain (no -ffast-math needed). */
static inline double dot(const double *a, const double *b, int len) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int k = 0;
    for (; k + 4 <= len; k += 4) {
        s0 += a[k] * b[k];
        s1 += a[k + 1] * b[k + 1];
        s2 += a[k + 2] * b[k + 2];
        s3 += a[k + 3] * b[k + 3];
    }
    for (; k < len; k++) s0 += a[k] * b[k];
    return (s0 + s1) + (s2 + s3);
}

void sqp_free(void *handle) {
    sqp_t *s = (sqp_t *)handle;
    if (!s) return;
    double **bufs[] = {&s->lb, &s->ub, &s->hess_r, &s->gn_w, &s->cw, &s->grad, &s->X, &s->JT, &s->omega,
                       &s->curv, &s->A, &s->lba, &s->uba_v, &s->hess, &s->hess0, &s->chol, &s->wjt, &s->d,
                       &s->lam, &s->lo, &s->up, &s->u_try, &s->mu_qp, &s->hd, &s->u_eval, &s->Jt, &s->R,
                       &s->x, &s->z, &s->dv, &s->r, &s->uact, &s->np_vec, &s->ax, &s->az, &s->inv_norm, &s->jg, &s->y1};
    for (size_t i = 0; i < sizeof(bufs) / sizeof(bufs[0]); i++) free(*bufs[i]);
    free(s->new_active);
    free(s->act_idx);
    free(s->act_side);
    free(s->side_of);
    free(s);
}

/* settings: tol, accept_step, kkt_tol, feas_tol, rho, qp_tol, dt, beta_max, v_min */
void *sqp_new(int n, int cap, void *fqp, void *fmerit, int sz_w, const double *settings, const double *lb,
              const double *ub, const double *hess_r, const double *gn_w) {
    sqp_t *s = (sqp_t *)calloc(1, sizeof(sqp_t));
    if (!s) return NULL;
    s->n = n;
    s->cap = cap;
    s->nc = n - 1;
    s->nv = 2 * n;
    s->nx = 4 * (n + 1);
    s->nr_cap = n + cap * s->nc;
    s->ncon_cap = s->nv + s->nr_cap;
    s->fqp = (casadi_fn)fqp;
    s->fmerit = (casadi_fn)fmerit;
    s->tol = settings[0];
    s->accept_step = settings[1];
    s->kkt_tol = settings[2];
    s->feas_tol = settings[3];
    s->rho = settings[4];
    s->qp_tol = settings[5];
    s->dt = settings[6];
    s->beta_max = settings[7];
    s->v_min = settings[8];
    int nv = s->nv, nx = s->nx, nr = s->nr_cap, ncon = s->ncon_cap;
    int ok = 1;
#define ALLOC(p, cnt) do { (p) = calloc((size_t)(cnt) + 1, sizeof(*(p))); ok = ok && (p) != NULL; } while (0)
    ALLOC(s->lb, nv);
    ALLOC(s->ub, nv);
    ALLOC(s->hess_r, nv * nv);
    ALLOC(s->gn_w, nx);
    ALLOC(s->cw, sz_w > 0 ? sz_w : 1);
    ALLOC(s->grad, nv);
    ALLOC(s->X, nx);
    ALLOC(s->JT, nv * nx);
    ALLOC(s->omega, nx);
    ALLOC(s->curv, nv * nv);
    ALLOC(s->A, nr * nv);
    ALLOC(s->lba, nr);
    ALLOC(s->uba_v, n);
    ALLOC(s->hess, nv * nv);
    ALLOC(s->hess0, nv * nv);
    ALLOC(s->chol, nv * nv);
    ALLOC(s->wjt, nv * nx);
    ALLOC(s->d, nv);
    ALLOC(s->lam, ncon);
    ALLOC(s->lo, ncon);
    ALLOC(s->up, ncon);
    ALLOC(s->u_try, nv);
    ALLOC(s->mu_qp, cap * s->nc);
    ALLOC(s->hd, nv);
    ALLOC(s->u_eval, nv);
    ALLOC(s->Jt, nv * nv);
    ALLOC(s->R, nv * nv);
    ALLOC(s->x, nv);
    ALLOC(s->z, nv);
    ALLOC(s->dv, nv);
    ALLOC(s->r, nv);
    ALLOC(s->uact, nv);
    ALLOC(s->np_vec, nv);
    ALLOC(s->ax, ncon);
    ALLOC(s->az, ncon);
    ALLOC(s->inv_norm, ncon);
    ALLOC(s->jg, nv);
    ALLOC(s->y1, nv);
    ALLOC(s->new_active, ncon);
    ALLOC(s->act_idx, nv);
    ALLOC(s->act_side, nv);
    ALLOC(s->side_of, ncon);
#undef ALLOC
    if (!ok) {
        sqp_free(s);
        return NULL;
    }
    memcpy(s->lb, lb, sizeof(double) * nv);
    memcpy(s->ub, ub, sizeof(double) * nv);
    memcpy(s->hess_r, hess_r, sizeof(double) * nv * nv);
    memcpy(s->gn_w, gn_w, sizeof(double) * nx);
    return s;
}

/* ---------------------------------------------------------------------------------------- */
/* CasADi evaluations                                                                        */

static int eval_qp(sqp_t *s, const double *u, const double *par, const double *mu) {
    s->arg[0] = u;
    s->arg[1] = par;
    s->arg[2] = mu;
    s->res[0] = &s->cost;
    s->res[1] = s->grad;
    s->res[2] = s->X;
    s->res[3] = s->JT;
    s->res[4] = s->omega;
    s->res[5] = s->curv;
    s->res[6] = &s->viol;
    s->res[7] = s->A;
    s->res[8] = s->lba;
    s->res[9] = s->uba_v;
    return s->fqp(s->arg, s->res, NULL, s->cw, 0);
}

static int eval_merit(sqp_t *s, const double *u, const double *par) {
    s->arg[0] = u;
    s->arg[1] = par;
    s->res[0] = &s->m_cost;
    s->res[1] = &s->m_viol;
    return s->fmerit(s->arg, s->res, NULL, s->cw, 0);
}

/* ---------------------------------------------------------------------------------------- */
/* Dense linear algebra (row-major)                                                          */

/* Lower Cholesky factor of the symmetric matrix a (lower triangle read) into l; 0 on success,
 * like LAPACK's dpotrf info: fails on a non-positive (or NaN) pivot. */
static int cholesky(const double *a, double *l, int n) {
    for (int j = 0; j < n; j++) {
        double *lj = l + (size_t)j * n;
        double sum = a[(size_t)j * n + j] - dot(lj, lj, j);
        if (!(sum > 0.0)) return j + 1;
        double piv = sqrt(sum);
        lj[j] = piv;
        for (int k = j + 1; k < n; k++) lj[k] = 0.0;
        for (int i = j + 1; i < n; i++) {
            double *li = l + (size_t)i * n;
            li[j] = (a[(size_t)i * n + j] - dot(li, lj, j)) / piv;
        }
    }
    return 0;
}

/* out = JT diag(w) JT^T + add1 (+ add2), exploiting dX_l/du_k = 0 for l <= k/2 (causality):
 * the rows of input stage i start at column 4 (i + 1). 2 x 2 blocks (phi_i, beta_i) x
 * (phi_j, beta_j): four independent sums per pass over the shared columns. */
static void weighted_gram(sqp_t *s, const double *w, const double *add1, const double *add2, double *out) {
    int n = s->n, nv = s->nv, nx = s->nx;
    for (int a = 0; a < nv; a++) {
        const double *ja = s->JT + (size_t)a * nx;
        double *wa = s->wjt + (size_t)a * nx;
        for (int c = 4 * (a / 2 + 1); c < nx; c++) wa[c] = ja[c] * w[c];
    }
    for (int ia = 0; ia < n; ia++) {
        int start = 4 * (ia + 1);
        const double *w0 = s->wjt + (size_t)(2 * ia) * nx, *w1 = w0 + nx;
        for (int ib = 0; ib <= ia; ib++) {
            const double *j0 = s->JT + (size_t)(2 * ib) * nx, *j1 = j0 + nx;
            double s00 = 0.0, s01 = 0.0, s10 = 0.0, s11 = 0.0;
            for (int c = start; c < nx; c++) {
                double x0 = w0[c], x1 = w1[c], y0 = j0[c], y1 = j1[c];
                s00 += x0 * y0;
                s01 += x0 * y1;
                s10 += x1 * y0;
                s11 += x1 * y1;
            }
            int a0 = 2 * ia, b0 = 2 * ib;
            double v[4] = {s00, s01, s10, s11};
            for (int da = 0; da < 2; da++) {
                for (int db = 0; db < 2; db++) {
                    int ra = a0 + da, rb = b0 + db;
                    if (rb > ra) continue; /* the diagonal block's upper entry: mirrored below */
                    size_t k = (size_t)ra * nv + rb;
                    double t = v[2 * da + db] + add1[k];
                    if (add2) t += add2[k];
                    out[k] = t;
                    out[(size_t)rb * nv + ra] = t;
                }
            }
        }
    }
}

/* ---------------------------------------------------------------------------------------- */
/* Dense strictly convex QP: min 0.5 d'Hd + g'd  s.t.  lo_i <= d_i <= up_i (i < nv),
 * lo_r <= A_r d <= up_r (rows), up >= BIG meaning none. Goldfarb-Idnani dual active set with
 * H = L L^T given. Stores J^T = (L^{-T} Q)^T in s->Jt (row j = column j of J), R upper
 * triangular (q x q) with Q^T L^{-1} N = [R; 0], N the active normals.
 * Output: d in s->x, multipliers in DAQP's sign convention in s->lam (H d + g + C^T lam = 0,
 * negative at active lower bounds, positive at active upper bounds), active sides in s->side_of.
 * warm: previous active set (+1 upper side, -1 lower side, 0 inactive): its independent
 * constraints seed the working set (see the warm start below), and are preferred when
 * choosing the next violated constraint. The primal solution does not depend on it. */

/* Constraint values ax (x for the bounds, A x for the rows) of the vector x. */
static void con_values(const sqp_t *s, int nr, const double *x, double *ax) {
    int nv = s->nv;
    for (int i = 0; i < nv; i++) ax[i] = x[i];
    for (int r = 0; r < nr; r++) ax[nv + r] = dot(s->A + (size_t)r * nv, x, nv);
}

/* Jt = L^{-1}, i.e. J = L^{-T}: the dual method's starting factorisation (no active constraint). */
static void build_j(sqp_t *s) {
    int nv = s->nv;
    double *Jt = s->Jt;
    const double *L = s->chol;
    memset(Jt, 0, sizeof(double) * nv * nv);
    for (int i = 0; i < nv; i++) {
        /* row i of L^{-1}: (L^{-1})_{ic} = (delta_ic - sum_{c<=k<i} L_ik (L^{-1})_{kc}) / L_ii */
        const double *li = L + (size_t)i * nv;
        double *ji = Jt + (size_t)i * nv;
        for (int k = 0; k < i; k++) {
            double lik = li[k];
            if (lik == 0.0) continue;
            const double *jk = Jt + (size_t)k * nv;
            for (int c = 0; c <= k; c++) ji[c] -= lik * jk[c];
        }
        ji[i] += 1.0;
        double inv = 1.0 / li[i];
        for (int c = 0; c <= i; c++) ji[c] *= inv;
    }
}

/* dv = J^T n_p for the normal of constraint c on side (lower: +a, upper: -a) */
static void jt_times_normal(sqp_t *s, int c, int side, double *dv) {
    int nv = s->nv;
    double sg = side > 0 ? -1.0 : 1.0;
    if (c < nv) {
        for (int j = 0; j < nv; j++) dv[j] = sg * s->Jt[(size_t)j * nv + c];
        return;
    }
    const double *a = s->A + (size_t)(c - nv) * nv;
    for (int j = 0; j < nv; j++) dv[j] = sg * dot(s->Jt + (size_t)j * nv, a, nv);
}

static void rotate_rows(double *restrict a, double *restrict b, int len, double c, double sn) {
    for (int k = 0; k < len; k++) {
        double x = a[k], y = b[k];
        a[k] = c * x + sn * y;
        b[k] = -sn * x + c * y;
    }
}

/* Givens rotation (c, sn) taking (a, b) to (h, 0), h = |(a, b)| (no overflow concern at these scales). */
static inline double givens(double a, double b, double *c, double *sn) {
    double h = sqrt(a * a + b * b);
    *c = a / h;
    *sn = b / h;
    return h;
}

/* Adds the constraint whose transformed normal is dv (= J^T n_p) at position q. */
static void qp_add(sqp_t *s, int q, double *dv) {
    int nv = s->nv;
    for (int j = nv - 1; j > q; j--) {
        double a = dv[j - 1], b = dv[j];
        if (b == 0.0) continue;
        double c, sn;
        dv[j - 1] = givens(a, b, &c, &sn);
        dv[j] = 0.0;
        rotate_rows(s->Jt + (size_t)(j - 1) * nv, s->Jt + (size_t)j * nv, nv, c, sn);
    }
    for (int i = 0; i <= q; i++) s->R[(size_t)i * nv + q] = dv[i];
    for (int i = q + 1; i < nv; i++) s->R[(size_t)i * nv + q] = 0.0;
}

/* Drops the active constraint at position k of q. */
static void qp_drop(sqp_t *s, int k, int q) {
    int nv = s->nv;
    double *R = s->R;
    s->side_of[s->act_idx[k]] = 0;
    for (int j = k; j < q - 1; j++) {
        for (int i = 0; i <= j + 1; i++) R[(size_t)i * nv + j] = R[(size_t)i * nv + j + 1];
        s->act_idx[j] = s->act_idx[j + 1];
        s->act_side[j] = s->act_side[j + 1];
        s->uact[j] = s->uact[j + 1];
    }
    for (int i = 0; i < nv; i++) R[(size_t)i * nv + q - 1] = 0.0;
    /* R is upper Hessenberg in columns k..q-2: restore the triangle with row rotations. */
    for (int j = k; j < q - 1; j++) {
        double a = R[(size_t)j * nv + j], b = R[(size_t)(j + 1) * nv + j];
        if (b == 0.0) continue;
        double c, sn;
        givens(a, b, &c, &sn);
        for (int l = j; l < q - 1; l++) {
            double x = R[(size_t)j * nv + l], y = R[(size_t)(j + 1) * nv + l];
            R[(size_t)j * nv + l] = c * x + sn * y;
            R[(size_t)(j + 1) * nv + l] = -sn * x + c * y;
        }
        R[(size_t)(j + 1) * nv + j] = 0.0;
        rotate_rows(s->Jt + (size_t)j * nv, s->Jt + (size_t)(j + 1) * nv, nv, c, sn);
    }
}

static int qp_solve(sqp_t *s, int nr, const double *g, const signed char *warm) {
    int nv = s->nv, ncon = nv + nr;
    double *Jt = s->Jt, *x = s->x, *z = s->z, *dv = s->dv, *r = s->r, *uact = s->uact;
    double *ax = s->ax, *az = s->az, *inv_norm = s->inv_norm;
    const double *L = s->chol;
    double tol = s->qp_tol;
    for (int i = 0; i < nv; i++) inv_norm[i] = 1.0;
    for (int c = nv; c < ncon; c++) inv_norm[c] = 0.0; /* rows' inverse norms: computed when needed */
    int any_warm = 0;
    if (warm)
        for (int c = 0; c < ncon; c++) any_warm |= warm[c] != 0;
    int jbuilt = 0;
    /* Warm start (an "S-pair" in Goldfarb-Idnani's terms): take the previous active set's
     * constraints (linearly independent ones, on the side they were active), solve the
     * equality-constrained QP on them, drop those with negative multipliers until none is
     * left; the dual method proceeds from that point exactly as from the unconstrained one. */
    memset(s->side_of, 0, (size_t)ncon);
    int q = 0;
    double *jg = s->jg, *y1 = s->y1;
    if (!any_warm) {
        /* x = -H^{-1} g by two triangular solves; J is built only once a constraint is needed. */
        for (int i = 0; i < nv; i++) {
            const double *li = L + (size_t)i * nv;
            y1[i] = (g[i] - dot(li, y1, i)) / li[i];
        }
        for (int i = nv - 1; i >= 0; i--) {
            double t = y1[i];
            for (int k = i + 1; k < nv; k++) t -= L[(size_t)k * nv + i] * x[k];
            x[i] = t / L[(size_t)i * nv + i];
        }
        for (int i = 0; i < nv; i++) x[i] = -x[i];
    } else {
        build_j(s);
        jbuilt = 1;
        for (int c = 0; c < ncon && q < nv; c++) {
            if (!warm[c]) continue;
            int side = warm[c] > 0 ? 1 : -1;
            if (side > 0 && !(s->up[c] < BIG)) continue;
            jt_times_normal(s, c, side, dv);
            double dd = 0.0, dd2 = 0.0;
            for (int j = 0; j < q; j++) dd += dv[j] * dv[j];
            for (int j = q; j < nv; j++) dd2 += dv[j] * dv[j];
            dd += dd2;
            if (!(dd2 > 1e-20 * dd)) continue; /* dependent on those already taken */
            qp_add(s, q, dv);
            s->act_idx[q] = c;
            s->act_side[q] = (signed char)side;
            s->side_of[c] = (signed char)side;
            q++;
        }
    for (;;) {
        for (int j = 0; j < nv; j++) jg[j] = dot(Jt + (size_t)j * nv, g, nv);
        if (q == 0) break;
        /* R^T y1 = b_A, u = R^{-1} (y1 + J1^T g) */
        for (int i = 0; i < q; i++) {
            int c = s->act_idx[i];
            double t = s->act_side[i] > 0 ? -s->up[c] : s->lo[c];
            for (int k = 0; k < i; k++) t -= s->R[(size_t)k * nv + i] * y1[k];
            y1[i] = t / s->R[(size_t)i * nv + i];
        }
        int worst = -1;
        double worst_u = 0.0;
        for (int i = q - 1; i >= 0; i--) {
            double t = y1[i] + jg[i];
            for (int k = i + 1; k < q; k++) t -= s->R[(size_t)i * nv + k] * uact[k];
            uact[i] = t / s->R[(size_t)i * nv + i];
        }
        for (int i = 0; i < q; i++) {
            if (!isfinite(uact[i])) return QP_ERROR;
            if (uact[i] < worst_u) {
                worst_u = uact[i];
                worst = i;
            }
        }
        if (worst < 0) break;
        qp_drop(s, worst, q);
        q--;
    }
    /* x = J1 y1 - J2 J2^T g */
    for (int k = 0; k < nv; k++) x[k] = 0.0;
    for (int j = 0; j < nv; j++) {
        const double *jr = Jt + (size_t)j * nv;
        double cj = j < q ? y1[j] : -jg[j];
        for (int k = 0; k < nv; k++) x[k] += jr[k] * cj;
    }
    }
    con_values(s, nr, x, ax);
    int budget = 20 * (ncon + nv) + 100;
    s->qp_iters = 0;
    for (;;) {
        /* Step 1: the most violated constraint (relative to its norm), those of the warm set first. */
        int p = -1, p_side = 0, p_warm = 0;
        double p_score = 0.0;
        for (int c = 0; c < ncon; c++) {
            double val = ax[c];
            double sl_lo = val - s->lo[c];
            double sl_up = s->up[c] - val; /* up = BIG (1e30) for none: never the smaller */
            double sl = sl_lo < sl_up ? sl_lo : sl_up;
            if (sl >= -tol || s->side_of[c]) continue;
            if (isnan(sl)) return QP_ERROR;
            int w = warm && warm[c];
            if (inv_norm[c] == 0.0) {
                double nn = dot(s->A + (size_t)(c - nv) * nv, s->A + (size_t)(c - nv) * nv, nv);
                inv_norm[c] = nn > 0.0 ? 1.0 / sqrt(nn) : 1.0;
            }
            double score = sl * inv_norm[c];
            if (p < 0 || (w && !p_warm) || (w == p_warm && score < p_score)) {
                p = c;
                p_side = sl_lo < sl_up ? -1 : 1;
                p_warm = w;
                p_score = score;
            }
        }
        if (p < 0) break;
        if (!jbuilt) {
            build_j(s);
            jbuilt = 1;
        }
        double u_plus = 0.0;
        double sg = p_side > 0 ? -1.0 : 1.0;
        double b = p_side > 0 ? -s->up[p] : s->lo[p];
        for (;;) {
            if (++s->qp_iters > budget) return QP_ERROR;
            double slack = sg * ax[p] - b;
            jt_times_normal(s, p, p_side, dv);
            double dd = 0.0, dd2 = 0.0;
            for (int j = 0; j < q; j++) dd += dv[j] * dv[j];
            for (int j = q; j < nv; j++) dd2 += dv[j] * dv[j];
            dd += dd2;
            /* r = R^{-1} d1 */
            for (int i = q - 1; i >= 0; i--) {
                double t = dv[i];
                for (int k = i + 1; k < q; k++) t -= s->R[(size_t)i * nv + k] * r[k];
                r[i] = t / s->R[(size_t)i * nv + i];
            }
            double t1 = INFINITY;
            int kdrop = -1;
            for (int j = 0; j < q; j++) {
                if (r[j] > 0.0) {
                    double ratio = uact[j] / r[j];
                    if (ratio < t1) {
                        t1 = ratio;
                        kdrop = j;
                    }
                }
            }
            double t2 = INFINITY;
            if (dd2 > 1e-24 * dd && dd2 > 0.0) t2 = -slack / dd2;
            if (t2 < 0.0) t2 = 0.0; /* slack went non-negative by roundoff: add without a step */
            if (!isfinite(t1) && !isfinite(t2)) return isnan(dd) ? QP_ERROR : QP_INFEASIBLE;
            if (!isfinite(t2)) {
                /* dual step only, then drop */
                for (int j = 0; j < q; j++) uact[j] -= t1 * r[j];
                u_plus += t1;
                uact[kdrop] = 0.0;
                qp_drop(s, kdrop, q);
                q--;
                continue;
            }
            double t = t2 <= t1 ? t2 : t1;
            /* primal step along z = J2 d2; constraint values follow */
            for (int k = 0; k < nv; k++) z[k] = 0.0;
            for (int j = q; j < nv; j++) {
                const double *jr = Jt + (size_t)j * nv;
                double dj = dv[j];
                for (int k = 0; k < nv; k++) z[k] += jr[k] * dj;
            }
            for (int k = 0; k < nv; k++) x[k] += t * z[k];
            con_values(s, nr, z, az);
            for (int c = 0; c < ncon; c++) ax[c] += t * az[c];
            for (int j = 0; j < q; j++) uact[j] -= t * r[j];
            u_plus += t;
            if (t2 <= t1) {
                if (q >= nv) return QP_ERROR;
                qp_add(s, q, dv);
                s->act_idx[q] = p;
                s->act_side[q] = (signed char)p_side;
                s->uact[q] = u_plus;
                s->side_of[p] = (signed char)p_side;
                q++;
                break;
            }
            uact[kdrop] = 0.0;
            qp_drop(s, kdrop, q);
            q--;
        }
    }
    if (!finite_all(x, nv)) return QP_ERROR;
    for (int c = 0; c < ncon; c++) s->lam[c] = 0.0;
    for (int j = 0; j < q; j++) s->lam[s->act_idx[j]] = s->act_side[j] > 0 ? uact[j] : -uact[j];
    return QP_OK;
}

/* ---------------------------------------------------------------------------------------- */
/* SQP                                                                                       */

/* H (in s->hess) made positive definite, with its Cholesky factor in s->chol; 0 on failure. */
static int convexify(sqp_t *s, int nr, const signed char *active) {
    int nv = s->nv;
    if (cholesky(s->hess, s->chol, nv) == 0) return 1;
    int any = 0;
    for (int c = 0; c < nv + nr; c++) any |= active[c] != 0;
    if (any) {
        double scale = 1.0;
        for (int i = 0; i < nv; i++) {
            double v = fabs(s->hess[(size_t)i * nv + i]);
            if (v > scale) scale = v;
        }
        double w = s->rho * scale;
        memcpy(s->hess0, s->hess, sizeof(double) * nv * nv);
        for (int r = 0; r < nr; r++) {
            if (!active[nv + r]) continue;
            const double *a = s->A + (size_t)r * nv;
            for (int i = 0; i < nv; i++) {
                double wa = w * a[i];
                if (wa == 0.0) continue;
                double *hi = s->hess0 + (size_t)i * nv;
                for (int k = 0; k < nv; k++) hi[k] += wa * a[k];
            }
        }
        for (int i = 0; i < nv; i++)
            if (active[i]) s->hess0[(size_t)i * nv + i] += w;
        if (cholesky(s->hess0, s->chol, nv) == 0) {
            memcpy(s->hess, s->hess0, sizeof(double) * nv * nv);
            return 1;
        }
    }
    weighted_gram(s, s->gn_w, s->hess_r, NULL, s->hess);
    return cholesky(s->hess, s->chol, nv) == 0;
}

/* One SQP run from u (in/out) and the active-set guess (in/out); mu in/out.
 * *evaluated: set when s->X/cost hold the qp function at the returned u. */
static int sqp_run(sqp_t *s, const double *par, int m, int iters_cap, int has_budget, double budget,
                   double t0, double elapsed0, double *u, double *mu, signed char *active, int *iters,
                   int *evaluated) {
    int n = s->n, nv = s->nv, nc = s->nc;
    int nr = n + m * nc, ncon = nv + nr, nmu = m * nc;
    double nu = 10.0;
    int status = ST_MAX_ITER;
    int it = 0;
    for (int k = 1; k <= iters_cap; k++) {
        it = k;
        if (has_budget && elapsed0 + (now_s() - t0) > budget) {
            status = ST_DEADLINE;
            break;
        }
        double tp0 = now_s();
        if (eval_qp(s, u, par, mu) != 0) {
            status = ST_ERROR;
            break;
        }
        double tp1 = now_s();
        s->prof[0] += tp1 - tp0;
        memcpy(s->u_eval, u, sizeof(double) * nv);
        *evaluated = 1;
        double cost = s->cost, viol = s->viol;
        if (!isfinite(cost) || !isfinite(viol) || !finite_all(s->grad, nv)) {
            status = ST_ERROR;
            break;
        }
        for (int i = 0; i < nv; i++) {
            s->up[i] = s->ub[i] - u[i];
            s->lo[i] = s->lb[i] - u[i];
        }
        for (int r = 0; r < nr; r++) {
            s->lo[nv + r] = s->lba[r];
            s->up[nv + r] = r < n ? s->uba_v[r] : BIG;
        }
        weighted_gram(s, s->omega, s->hess_r, s->curv, s->hess);
        double tp2 = now_s();
        s->prof[1] += tp2 - tp1;
        if (!convexify(s, nr, active)) {
            status = ST_ERROR;
            break;
        }
        double tp3 = now_s();
        s->prof[2] += tp3 - tp2;
        int flag = qp_solve(s, nr, s->grad, active);
        double tp4 = now_s();
        s->prof[3] += tp4 - tp3;
        if (flag != QP_OK) {
            status = flag == QP_INFEASIBLE ? ST_INFEASIBLE : ST_ERROR;
            break;
        }
        const double *d = s->x, *lam = s->lam;
        int settled = 1;
        for (int c = 0; c < ncon; c++) {
            signed char na = lam[c] > 0.0 ? 1 : (lam[c] < 0.0 ? -1 : 0);
            if ((na != 0) != (active[c] != 0)) settled = 0;
            active[c] = na;
        }
        for (int j = 0; j < nmu; j++) s->mu_qp[j] = -lam[3 * n + j];
        double step_norm = 0.0, gmax = 0.0, hdmax = 0.0;
        for (int i = 0; i < nv; i++) {
            if (fabs(d[i]) > step_norm) step_norm = fabs(d[i]);
            if (fabs(s->grad[i]) > gmax) gmax = fabs(s->grad[i]);
        }
        int converged = step_norm <= s->tol;
        if (!converged && step_norm <= 1e-2) {
            for (int i = 0; i < nv; i++) {
                const double *hi = s->hess + (size_t)i * nv;
                double t = 0.0;
                for (int k = 0; k < nv; k++) t += hi[k] * d[k];
                if (fabs(t) > hdmax) hdmax = fabs(t);
            }
            converged = hdmax <= s->kkt_tol * (1.0 + gmax);
        }
        if (viol <= s->feas_tol && converged) {
            memcpy(mu, s->mu_qp, sizeof(double) * nmu);
            status = ST_OPTIMAL;
            break;
        }
        /* l1 merit line search */
        double lmax = 0.0;
        for (int c = nv; c < ncon; c++)
            if (fabs(lam[c]) > lmax) lmax = fabs(lam[c]);
        if (1.1 * lmax + 1.0 > nu) nu = 1.1 * lmax + 1.0;
        double merit0 = cost + nu * viol;
        double gd = 0.0;
        for (int i = 0; i < nv; i++) gd += s->grad[i] * d[i];
        double slope = gd - nu * viol;
        if (slope > 0.0) slope = 0.0;
        double alpha = 1.0;
        double slack_tol = 1e-12 * (fabs(merit0) > 1.0 ? fabs(merit0) : 1.0);
        for (int ls = 0; ls < 12; ls++) {
            for (int i = 0; i < nv; i++) {
                double v = u[i] + alpha * d[i];
                v = v > s->lb[i] ? v : s->lb[i];
                v = v < s->ub[i] ? v : s->ub[i];
                s->u_try[i] = v;
            }
            if (eval_merit(s, s->u_try, par) != 0) {
                s->m_cost = NAN;
                s->m_viol = NAN;
            }
            if (s->m_cost + nu * s->m_viol <= merit0 + 1e-4 * alpha * slope + slack_tol) break;
            alpha *= 0.5;
        }
        memcpy(u, s->u_try, sizeof(double) * nv);
        s->prof[4] += now_s() - tp4;
        *evaluated = 0;
        for (int j = 0; j < nmu; j++) mu[j] += alpha * (s->mu_qp[j] - mu[j]);
        if (alpha == 1.0 && settled && step_norm <= s->accept_step && s->m_viol <= s->feas_tol) {
            status = ST_OPTIMAL;
            break;
        }
    }
    *iters = it;
    return status;
}

/* One solve: SQP from u (in: guess; out: plan) with the active-set guess `active`
 * (in; out: the last QP's active set, 3n + m nc entries) and multipliers mu (in/out);
 * the braking retry when the first QP is infeasible; X and cost of the returned plan.
 * out[0] = cost, out[1] = iterations, out[2] = dual active-set iterations of the last QP,
 * out[3..8] = s->prof. budget < 0: no deadline (the caller maps a negative budget to 0).
 * elapsed0: seconds already spent by the caller since its solve started. Returns the status. */
int sqp_solve(void *handle, const double *par, int m, int iters_cap, double budget, double elapsed0,
              double *u, double *mu, signed char *active, double *X, double *out) {
    sqp_t *s = (sqp_t *)handle;
    double t0 = now_s();
    int n = s->n, nv = s->nv;
    int ncon = nv + n + m * s->nc, nmu = m * s->nc;
    int has_budget = budget >= 0.0;
    int it = 0, it2 = 0, evaluated = 0;
    if (m < 0 || m > s->cap) return ST_ERROR;
    int status = sqp_run(s, par, m, iters_cap, has_budget, budget, t0, elapsed0, u, mu, active, &it, &evaluated);
    if (status == ST_INFEASIBLE && it == 1) {
        for (int j = 0; j < nmu; j++) mu[j] = 0.0;
        memset(active, 0, (size_t)ncon);
        double v = par[3];
        for (int k = 0; k < n; k++) {
            double room = v - s->v_min;
            if (room < 0.0) room = 0.0;
            room /= s->dt;
            double beta = -(s->beta_max < room ? s->beta_max : room);
            u[2 * k] = 0.0;
            u[2 * k + 1] = beta;
            v += s->dt * beta;
        }
        evaluated = 0;
        status = sqp_run(s, par, m, iters_cap - 1, has_budget, budget, t0, elapsed0, u, mu, active, &it2, &evaluated);
        it += it2;
    }
    if (!evaluated || memcmp(s->u_eval, u, sizeof(double) * nv) != 0) {
        if (eval_qp(s, u, par, mu) != 0) {
            s->cost = NAN;
            for (int i = 0; i < s->nx; i++) s->X[i] = NAN;
            status = ST_ERROR;
        }
    }
    memcpy(X, s->X, sizeof(double) * s->nx);
    out[0] = s->cost;
    out[1] = (double)it;
    out[2] = (double)s->qp_iters;
    s->prof[5] += now_s() - t0;
    for (int i = 0; i < 6; i++) out[3 + i] = s->prof[i];
    return status;
}
