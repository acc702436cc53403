/* The interior point's iteration in C, one call per solve (docs/optimize.md, "A solver of our
 * own", "The iteration in C").
 *
 * A port of optimize/ipm.py's _Run, which stays the reference: each function below names the
 * Python method it mirrors and does its operations in the same order (numpy's pairwise sums
 * included), so the iterates agree to rounding (the dot products' order is BLAS's in Python).
 * The algorithm's constants are not repeated here: ipm_constants is filled from ipm.py's module
 * constants by optimize/ipm_c.py. The NLP is evaluated through a ric_evaluator (stage_eval.h);
 * the KKT step is riccati_kkt.c's (its workspace API), compiled into the same library. Both
 * barrier updates are here: the monotone one and the adaptive one (IPOPT's quality-function
 * oracle with its obj-constr-filter globalisation, ipm._Run._barrier).
 *
 * An evaluation that returns nonzero is a failed trial point (rejected, as a NaN is in Python);
 * at the start or at an accepted point it ends the solve (IPM_INVALID_NUMBER).
 *
 * Python (ipm_hooks): the library is called with the GIL held and lets go of it for the solve
 * (hooks->save), so other Python threads run meanwhile; it takes it back to poll
 * hooks->check (Python's PyErr_CheckSignals) before an evaluation or an iteration, at most once
 * per hooks->interval_s of process CPU time (a shorter solve takes it back only at its end):
 * nonzero ends the solve with IPM_STOPPED, and no evaluator is called after it (a signal
 * handler's exception, Interrupted, is then set, and ctypes raises it once the call returns with
 * the GIL held again). A Python evaluator's callbacks take the GIL
 * themselves (ctypes) and set *hooks->done when they end normally: one that did not (an
 * exception escaped it before its `try`: a signal handler's) stops the solve the same way.
 *
 * Kept workspaces (ipm_ws): what a solve allocates and derives from the structure alone (the
 * KKT workspace, the block gathers, the stage offsets, the scratch) is kept from one call to the
 * next, re-made only for a problem of another structure.
 *
 * Built by optimize/ipm_c.py through starship_mj/cbuild.py. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "stage_eval.h"

/* riccati_kkt.c's workspace API (ric_solve's arrays and returns: 0; k + 1 a wrong inertia at
 * stage k; -1 out of memory; -2 a NaN or an infinity in the blocks or the solution). */
typedef struct ric_ws ric_ws;
ric_ws *ric_ws_create(int N, const int *nx, const int *nu, const int *ne, const int *ni);
int ric_ws_solve(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                 const double *CD, const double *e, const double *GI, const double *sig,
                 const double *diag, double delta, double rtol, double atol, double *z, double *pi,
                 double *mu);
int ric_ws_resolve(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                   const double *CD, const double *e, const double *GI, const double *sig, const double *diag,
                   double delta, double *z, double *pi, double *mu);
void ric_ws_free(ric_ws *ws);
#define RIC_OUT_OF_MEMORY (-1)

/* Return statuses (optimize/ipm_c.py maps them to IPOPT's names). */
enum {
    IPM_SUCCEEDED = 0,
    IPM_MAX_ITER = 1,
    IPM_MAX_CPU = 2,
    IPM_STEP_FAILED = 3,
    IPM_RESTORATION_FAILED = 4,
    IPM_INVALID_NUMBER = 5,
    IPM_STOPPED = 6,
    IPM_OUT_OF_MEMORY = -1
};

/* One call's problem (ipm._Problem and its _Structure): sizes, index arrays (0-based), the
 * variable bounds as given (lbx, ubx: the run relaxes them, as ipm._Problem does). Stage k's
 * variables are nx[k] + nu[k] consecutive entries of w; its inequality rows (ni[k], consecutive
 * in idx_in) have the dense Jacobian block GI_k (ni[k] x nz_k, column-major). */
typedef struct ipm_problem {
    int n_w, n_g, n_raw, N;
    const int *nx, *nu, *ne, *ni;
    int n_l, n_u, n_fix, n_eq, n_in, n_gap, n_e;
    const int *idx_l, *idx_u, *idx_fix, *idx_eq, *idx_in, *gap_rows, *mu_row, *e_src;
    int n_H, n_AB, n_CD, n_GI;
    const int *gat_H, *gat_AB, *gat_CD, *gat_GI;
    const double *lbx, *ubx;
    double row_relax;
} ipm_problem;

/* ipm.IPMOptions (the monotone barrier's); `duals`: the bound and slack multipliers are given
 * (in zl, zu, v on entry, pushed already); `least_squares_y`: the equality multipliers start at
 * their least-squares estimate (always with `duals`). */
typedef struct ipm_options {
    double tol, mu_init, bound_push, bound_frac, max_cpu_s;
    int max_iter, warm, print_level, duals, least_squares_y, adaptive;
} ipm_options;

/* ipm.py's module constants, and riccati.py's rank test. */
typedef struct ipm_constants {
    double kappa_eps, kappa_mu, theta_mu, tau_min, s_max, kappa_sigma;
    double gamma_theta, gamma_phi, delta_switch, s_theta, s_phi, eta_phi, gamma_alpha;
    double mu_min_factor, soc_kappa;
    double delta_w0, kappa_w_minus, kappa_w_plus, kappa_w_plus_first, delta_w_min, delta_w_max;
    double theta_max_factor, theta_min_factor, backtrack;
    double rank_rtol, rank_atol, y_init_max;
    /* the adaptive barrier's */
    double adaptive_monotone_init, mu_max_fact, mu_min_adaptive, filter_margin_fact;
    double filter_max_margin;
    double sigma_max, sigma_min, sigma_tol, golden;
    double bound_relax; /* bound_relax_factor */
    int soc_max, sigma_steps;
} ipm_constants;

/* What RiccatiSolver.stats reports, and the last derivatives' f; n_factor of the n_kkt KKT
 * solves factorised (ric_ws_solve), n_resolve reused the last factors (ric_ws_resolve). */
typedef struct ipm_result {
    double f, kkt_s, eval_s, cpu_s;
    int iter_count, status, n_kkt, n_factor, n_resolve;
} ipm_result;

/* How the loop meets Python (module comment); NULL: no polls, the GIL held throughout. */
typedef struct ipm_hooks {
    int (*check)(void);       /* PyErr_CheckSignals (GIL held), or NULL: no polls */
    void *(*save)(void);      /* PyEval_SaveThread, or NULL: the GIL stays held */
    void (*restore)(void *);  /* PyEval_RestoreThread */
    double interval_s;        /* the least CPU time between two polls */
    int *done;                /* set to 1 by a Python evaluator's callback that ended normally,
                                 or NULL (an evaluator in C) */
} ipm_hooks;

typedef struct {
    const ipm_problem *p;
    const ipm_options *o;
    const ipm_constants *c;
    const ric_evaluator *ev;
    /* the iterate (ipm._Point), in the caller's arrays */
    double *w, *s, *y, *zl, *zu, *v, *fixed_mult;
    /* the relaxed bounds (ipm._Problem's lo, hi) and the fixed variables' values */
    double *lo, *hi, *fixed_value;
    /* the derivatives at it (the `d` of ipm._Run.solve) */
    double f, *g, *grad_f, *jt_y, *raw;
    /* a trial point and its values */
    double *w_t, *s_t, f_t, *g_t;
    /* the step, and a second-order correction's */
    double *dw, *ds, *dy, *dzl, *dzu, *dv, *grad_b, *dw_c, *ds_c, *fixed_step;
    /* scratch */
    double *res, *res_c, *dl, *du, *lam, *tmp, *xi;
    /* the KKT blocks and solution */
    double *H, *rhs, *AB, *b, *CD, *e, *GI, *sig_s, *sig_w, *z, *pi, *mu_rows;
    int *w_off, *i_off, *gi_off; /* stage k's first variable, inequality row, GI entry */
    /* The gathers of H, AB, CD and GI from raw less their reads of raw's zero slot (those
     * entries of the blocks are structurally zero and stay as allocated: zero). */
    int n_gather[4], *gather_dst[4], *gather_src[4];
    int blocks_current; /* H, AB, CD, GI hold the gathers of the current raw */
    unsigned char *is_l, *is_u, *is_fix;
    double *filt; /* (theta, phi) pairs */
    int n_filt, cap_filt;
    double delta_last, kkt_s, eval_s, tau;
    int n_kkt, n_factor, n_resolve, stopped;
    int oom; /* an allocation failed: the solve ends IPM_OUT_OF_MEMORY, whatever else failed */
    /* the adaptive barrier: its mode, progress filter ((f, theta) pairs), mu's bounds, the
     * errors' by-products, the affine step, and the quality function's stacked arrays */
    int free_mode, n_prog, cap_prog;
    double *prog, mu_min_a, mu_max_a, compl_avg, dual_sq, primal_sq, delta_now;
    double *dw_a, *ds_a, *dy_a, *dzl_a, *dzu_a, *dv_a, *grad_b_a, *fixed_a, *sq;
    double *q_gap, *q_mult, *aff_p, *aff_d, *cen_p, *cen_d, *q_dp, *q_dd;
    double *q_lim_gap, *q_lim_mult; /* -tau q_gap, -tau q_mult (to_boundary's numerators) */
    const struct ipm_hooks *hooks;
    void *gil;        /* the thread state hooks->save gave, NULL while the GIL is held */
    double last_poll; /* CPU time of the last poll (the first: an interval into the solve) */
    ric_ws *ws;       /* the KKT solves' workspace (the ipm_ws's) */
} Run;

static double cpu_now(void) { return (double)clock() / (double)CLOCKS_PER_SEC; }

/* Python's max(a, b) and min(a, b) (the first unless the second is strictly beyond it). */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* numpy's np.maximum / np.minimum: NaN propagates. */
static double np_maximum(double a, double b) { return (isnan(a) || a >= b) ? a : b; }
static double np_minimum(double a, double b) { return (isnan(a) || a <= b) ? a : b; }

/* numpy's pairwise summation of a contiguous float64 array (np.sum's order). */
static double psum(const double *a, int n) {
    if (n < 8) {
        double r = 0.0;
        for (int i = 0; i < n; i++) r += a[i];
        return r;
    }
    if (n <= 128) {
        double r[8];
        int i;
        for (int j = 0; j < 8; j++) r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    int n2 = n / 2;
    n2 -= n2 % 8;
    return psum(a, n2) + psum(a + n2, n - n2);
}

/* np.max(a, initial=init): NaN propagates. */
static double np_max(const double *a, int n, double init) {
    double r = init;
    for (int i = 0; i < n; i++) {
        if (isnan(a[i])) return a[i];
        if (a[i] > r) r = a[i];
    }
    return r;
}

/* _to_boundary: the largest alpha in (0, 1] with x + alpha sign dx >= (1 - tau) x; dx is read
 * at idx (all of it when idx is NULL). */
static double to_boundary(const double *x, const double *dx, const int *idx, double sign, int n,
                          double tau) {
    double m = INFINITY;
    int any = 0;
    for (int i = 0; i < n; i++) {
        double d = sign * dx[idx ? idx[i] : i];
        if (!(d < 0.0)) continue;
        double a = -tau * x[i] / d;
        if (!any || isnan(a) || a < m) m = a;
        any = 1;
        if (isnan(m)) break;
    }
    return any ? py_min(1.0, m) : 1.0;
}

/* Whether the solve is to stop: the poll said so, now or before (then no evaluator is called
 * again: with Python's handlers, an exception is set). */
static int poll(Run *r) {
    const ipm_hooks *h = r->hooks;
    if (r->stopped || !h || !h->check) return r->stopped;
    double now = cpu_now();
    if (now - r->last_poll < h->interval_s) return 0;
    r->last_poll = now;
    if (r->gil) h->restore(r->gil);
    int rc = h->check();
    if (r->gil) r->gil = h->save();
    if (rc != 0) r->stopped = 1;
    return r->stopped;
}

/* Before an evaluation: a Python evaluator's callback is to say it ended. */
static void evaluating(Run *r) {
    if (r->hooks && r->hooks->done) *r->hooks->done = 0;
}

/* After it: its return, or 1 with the solve stopped when a Python callback did not end
 * normally (what it returned is then undefined). */
static int evaluated(Run *r, int rc) {
    if (r->hooks && r->hooks->done && !*r->hooks->done) {
        r->stopped = 1;
        return 1;
    }
    return rc;
}

/* _values: f and g at w through the evaluator (timed); 1 when it failed or the solve stops. */
static int values(Run *r, const double *w, double *f, double *g) {
    if (poll(r)) return 1;
    double t0 = cpu_now();
    evaluating(r);
    int rc = evaluated(r, r->ev->values(r->ev->ctx, w, f, g));
    r->eval_s += cpu_now() - t0;
    return rc;
}

/* The gaps to the relaxed bounds, (w - lo)[has_l] and (hi - w)[has_u]. */
static void gaps(const Run *r, const double *w, double *dl, double *du) {
    const ipm_problem *p = r->p;
    for (int i = 0; i < p->n_l; i++) dl[i] = w[p->idx_l[i]] - r->lo[p->idx_l[i]];
    for (int i = 0; i < p->n_u; i++) du[i] = r->hi[p->idx_u[i]] - w[p->idx_u[i]];
}

/* residual: the rows' residuals, c_E and c_I + relax - s. */
static void residual(const Run *r, const double *g, const double *s, double *out) {
    const ipm_problem *p = r->p;
    memcpy(out, g, sizeof(double) * (size_t)p->n_g);
    for (int i = 0; i < p->n_in; i++) out[p->idx_in[i]] += p->row_relax - s[i];
}

/* _theta: the constraint violation (1-norm). */
static double theta_of(Run *r, const double *g, const double *s) {
    const ipm_problem *p = r->p;
    for (int i = 0; i < p->n_eq; i++) r->tmp[i] = fabs(g[p->idx_eq[i]]);
    double a = psum(r->tmp, p->n_eq);
    for (int i = 0; i < p->n_in; i++) r->tmp[i] = fabs(g[p->idx_in[i]] + p->row_relax - s[i]);
    return a + psum(r->tmp, p->n_in);
}

/* _phi: the barrier objective (inf outside the bounds). */
static double phi_of(Run *r, double f, const double *w, const double *s, double mu) {
    const ipm_problem *p = r->p;
    double *dl = r->tmp, *du = r->tmp + p->n_l, *ls = r->tmp + p->n_l + p->n_u;
    gaps(r, w, dl, du);
    for (int i = 0; i < p->n_l; i++)
        if (dl[i] <= 0.0) return INFINITY;
    for (int i = 0; i < p->n_u; i++)
        if (du[i] <= 0.0) return INFINITY;
    for (int i = 0; i < p->n_in; i++)
        if (s[i] <= 0.0) return INFINITY;
    for (int i = 0; i < p->n_l; i++) dl[i] = log(dl[i]);
    for (int i = 0; i < p->n_u; i++) du[i] = log(du[i]);
    for (int i = 0; i < p->n_in; i++) ls[i] = log(s[i]);
    return f - mu * (psum(dl, p->n_l) + psum(du, p->n_u) + psum(ls, p->n_in));
}

/* _errors: (E_mu, E_0), IPOPT's scaled optimality errors of the barrier problem and the NLP. */
static void errors(Run *r, double mu, double *e_mu, double *e_0) {
    const ipm_problem *p = r->p;
    const ipm_constants *c = r->c;
    double *dual = r->tmp, *prods = r->xi;
    for (int i = 0; i < p->n_w; i++) dual[i] = r->grad_f[i] + r->jt_y[i];
    for (int i = 0; i < p->n_l; i++) dual[p->idx_l[i]] -= r->zl[i];
    for (int i = 0; i < p->n_u; i++) dual[p->idx_u[i]] += r->zu[i];
    for (int i = 0; i < p->n_fix; i++) dual[p->idx_fix[i]] = 0.0;
    int n_free = 0;
    for (int i = 0; i < p->n_w; i++)
        if (!r->is_fix[i]) r->sq[n_free++] = dual[i] * dual[i];
    int n_d = n_free + p->n_in;
    r->dual_sq = psum(r->sq, n_free) / (double)(n_d > 1 ? n_d : 1);
    for (int i = 0; i < p->n_w; i++) dual[i] = fabs(dual[i]);
    double dual_max = np_max(dual, p->n_w, 0.0);
    for (int i = 0; i < p->n_eq; i++) dual[i] = fabs(r->g[p->idx_eq[i]]);
    double primal = np_max(dual, p->n_eq, 0.0);
    for (int i = 0; i < p->n_in; i++)
        dual[i] = fabs(r->g[p->idx_in[i]] + p->row_relax - r->s[i]);
    primal = py_max(primal, np_max(dual, p->n_in, 0.0));
    gaps(r, r->w, r->dl, r->du);
    int n_z = p->n_l + p->n_u + p->n_in;
    for (int i = 0; i < p->n_l; i++) prods[i] = r->dl[i] * r->zl[i];
    for (int i = 0; i < p->n_u; i++) prods[p->n_l + i] = r->du[i] * r->zu[i];
    for (int i = 0; i < p->n_in; i++) prods[p->n_l + p->n_u + i] = r->s[i] * r->v[i];
    double z_sum = psum(r->zl, p->n_l) + psum(r->zu, p->n_u) + psum(r->v, p->n_in);
    for (int i = 0; i < p->n_eq; i++) dual[i] = fabs(r->y[p->idx_eq[i]]);
    double y_sum = psum(dual, p->n_eq);
    int n_all = p->n_w + p->n_g;
    double s_d = py_max(c->s_max, (y_sum + z_sum) / (n_all > 1 ? n_all : 1)) / c->s_max;
    double s_c = py_max(c->s_max, z_sum / (n_z > 1 ? n_z : 1)) / c->s_max;
    double dual_inf = dual_max / s_d;
    for (int i = 0; i < n_z; i++) dual[i] = fabs(prods[i] - mu);
    *e_mu = py_max(py_max(dual_inf, primal), np_max(dual, n_z, 0.0) / s_c);
    for (int i = 0; i < n_z; i++) dual[i] = fabs(prods[i]);
    double compl = np_max(dual, n_z, 0.0);
    *e_0 = py_max(py_max(dual_inf, primal), compl / s_c);
    r->compl_avg = n_z ? psum(prods, n_z) / (double)n_z : 0.0;
    residual(r, r->g, r->s, r->sq);
    for (int i = 0; i < p->n_g; i++) r->sq[i] *= r->sq[i];
    r->primal_sq = psum(r->sq, p->n_g) / (double)(p->n_g > 1 ? p->n_g : 1);
}

/* _barrier (monotone): IPOPT's Fiacco-McCormick update while the barrier problem is solved. */
static double barrier(Run *r, double mu, double e_mu) {
    const ipm_constants *c = r->c;
    double mu_min = r->o->tol * c->mu_min_factor, e_0;
    while (mu > mu_min && e_mu <= c->kappa_eps * mu) {
        mu = py_max(mu_min, py_min(c->kappa_mu * mu, pow(mu, c->theta_mu)));
        errors(r, mu, &e_mu, &e_0);
    }
    return mu;
}

/* _kkt: the Riccati solve with IPOPT's inertia correction of delta_w; 0, 1 (NotPositiveDefinite,
 * NonFiniteKKT included, beyond DELTA_W_MAX) or IPM_OUT_OF_MEMORY (ric_solve's -1). */
static int kkt(Run *r, int fixed) {
    const ipm_constants *c = r->c;
    double t0 = cpu_now(), delta = fixed ? r->delta_now : 0.0;
    int rc = 0;
    for (;;) {
        r->n_kkt++;
        if (fixed)
            r->n_resolve++;
        else
            r->n_factor++;
        int st = fixed /* the last solve's matrix (the affine step's): its factors again */
                     ? ric_ws_resolve(r->ws, r->H, r->rhs, r->AB, r->b, r->CD, r->e, r->GI,
                                      r->sig_s, r->sig_w, delta, r->z, r->pi, r->mu_rows)
                     : ric_ws_solve(r->ws, r->H, r->rhs, r->AB, r->b, r->CD, r->e, r->GI,
                                    r->sig_s, r->sig_w, delta, c->rank_rtol, c->rank_atol, r->z,
                                    r->pi, r->mu_rows);
        if (st == 0) break;
        if (st == RIC_OUT_OF_MEMORY) {
            rc = IPM_OUT_OF_MEMORY, r->oom = 1;
            break;
        }
        if (fixed) { /* the perturbation found for this matrix before: one solve */
            rc = 1;
            break;
        }
        /* Not positive definite (k + 1), or a NaN or an infinity (-2: riccati.NonFiniteKKT,
         * a NotPositiveDefinite in Python): raise delta. */
        if (delta == 0.0)
            delta = r->delta_last == 0.0 ? c->delta_w0
                                         : py_max(c->delta_w_min, c->kappa_w_minus * r->delta_last);
        else
            delta *= r->delta_last == 0.0 ? c->kappa_w_plus_first : c->kappa_w_plus;
        if (delta > c->delta_w_max) {
            rc = 1;
            break;
        }
    }
    if (rc == 0 && !fixed) {
        if (delta > 0.0) r->delta_last = delta;
        r->delta_now = delta;
    }
    r->kkt_s += cpu_now() - t0;
    return rc;
}

/* rhs = base + jac_i' xi, stage by stage (the rows in order, as scipy's CSC product). */
static void plus_jac_i_t(Run *r, const double *base, const double *xi, double *rhs) {
    const ipm_problem *p = r->p;
    for (int k = 0; k <= p->N; k++) {
        int nz = p->nx[k] + p->nu[k], ni = p->ni[k], w0 = r->w_off[k], i0 = r->i_off[k];
        const double *G = r->GI + r->gi_off[k];
        for (int col = 0; col < nz; col++) {
            double t = 0.0;
            for (int row = 0; row < ni; row++) t += G[row + (size_t)col * ni] * xi[i0 + row];
            rhs[w0 + col] = base[w0 + col] + t;
        }
    }
}

/* The KKT block `which` (0..3: H, AB, CD, GI) gathered from raw (StageBlocks.gathers). */
static void gather(Run *r, int which, double *block) {
    const int *dst = r->gather_dst[which], *src = r->gather_src[which];
    for (int i = 0; i < r->n_gather[which]; i++) block[dst[i]] = r->raw[src[i]];
}

/* The derivatives at the iterate with the rows' multipliers in lam (timed); the KKT blocks then
 * no longer hold raw's gathers. 0, or the evaluator's failure. */
static int derivatives(Run *r) {
    const ipm_problem *p = r->p;
    double t0 = cpu_now();
    evaluating(r);
    int rc = evaluated(r, r->ev->derivatives(r->ev->ctx, r->w, r->lam, &r->f, r->g, r->grad_f,
                                             r->jt_y, r->raw));
    r->eval_s += cpu_now() - t0;
    r->raw[p->n_raw - 2] = 0.0, r->raw[p->n_raw - 1] = 1.0;
    r->blocks_current = 0;
    return rc;
}

/* The KKT blocks gathered from raw, once per derivatives (the steps of one iteration share
 * them). */
static void gather_blocks(Run *r) {
    if (r->blocks_current) return;
    gather(r, 0, r->H), gather(r, 1, r->AB), gather(r, 2, r->CD), gather(r, 3, r->GI);
    r->blocks_current = 1;
}

/* _step: the primal-dual step (dw, ds; with `full`, also dy, dzl, dzu, dv, grad_b and
 * fixed_step, the fixed variables' multipliers) at the iterate; `res` is the rows' residuals
 * (residual() at the iterate, or a second-order correction's: _second_order keeps only its dw
 * and ds, so the fixed variables' multipliers stay the full step's, as in the Python). */
static int step(Run *r, double mu, const double *res, double *dw, double *ds, int full,
                int fixed_delta) {
    const ipm_problem *p = r->p;
    double *dl = r->dl, *du = r->du;
    gather_blocks(r);
    gaps(r, r->w, dl, du);
    memset(r->sig_w, 0, sizeof(double) * (size_t)p->n_w);
    for (int i = 0; i < p->n_l; i++) r->sig_w[p->idx_l[i]] += r->zl[i] / dl[i];
    for (int i = 0; i < p->n_u; i++) r->sig_w[p->idx_u[i]] += r->zu[i] / du[i];
    for (int i = 0; i < p->n_in; i++) r->sig_s[i] = r->v[i] / r->s[i];
    double *grad_b = r->grad_b;
    memcpy(grad_b, r->grad_f, sizeof(double) * (size_t)p->n_w);
    for (int i = 0; i < p->n_l; i++) grad_b[p->idx_l[i]] -= mu / dl[i];
    for (int i = 0; i < p->n_u; i++) grad_b[p->idx_u[i]] += mu / du[i];
    for (int i = 0; i < p->n_in; i++)
        r->xi[i] = r->sig_s[i] * res[p->idx_in[i]] - mu / r->s[i];
    plus_jac_i_t(r, grad_b, r->xi, r->rhs);
    for (int i = 0; i < p->n_gap; i++) r->b[i] = -res[p->gap_rows[i]];
    for (int i = 0; i < p->n_e; i++) r->e[i] = p->e_src[i] < p->n_g ? res[p->e_src[i]] : 0.0;
    int rc = kkt(r, fixed_delta);
    if (rc != 0) return rc;
    memcpy(dw, r->z, sizeof(double) * (size_t)p->n_w);
    for (int i = 0; i < p->n_fix; i++) dw[p->idx_fix[i]] = 0.0;
    /* ds = jac_i dw + r_i, row by row (scipy's CSR product). */
    for (int k = 0; k <= p->N; k++) {
        int nz = p->nx[k] + p->nu[k], ni = p->ni[k], w0 = r->w_off[k], i0 = r->i_off[k];
        const double *G = r->GI + r->gi_off[k];
        for (int row = 0; row < ni; row++) {
            double t = 0.0;
            for (int col = 0; col < nz; col++) t += G[row + (size_t)col * ni] * dw[w0 + col];
            ds[i0 + row] = t + res[p->idx_in[i0 + row]];
        }
    }
    if (!full) return 0;
    for (int i = 0, j = 0; i < p->n_e; i++)
        if (p->mu_row[i] < 0) r->fixed_step[j++] = r->mu_rows[i];
    memset(r->dy, 0, sizeof(double) * (size_t)p->n_g);
    for (int i = 0; i < p->n_gap; i++) r->dy[p->gap_rows[i]] = r->pi[i];
    for (int i = 0; i < p->n_e; i++)
        if (p->mu_row[i] >= 0) r->dy[p->mu_row[i]] = r->mu_rows[i];
    for (int i = 0; i < p->n_g; i++) r->dy[i] -= r->y[i];
    for (int i = 0; i < p->n_in; i++)
        r->dv[i] = mu / r->s[i] - r->v[i] - r->sig_s[i] * ds[i];
    for (int i = 0; i < p->n_l; i++)
        r->dzl[i] = mu / dl[i] - r->zl[i] - (r->zl[i] / dl[i]) * dw[p->idx_l[i]];
    for (int i = 0; i < p->n_u; i++)
        r->dzu[i] = mu / du[i] - r->zu[i] + (r->zu[i] / du[i]) * dw[p->idx_u[i]];
    return 0;
}

/* The largest primal step to the boundary of a step (dw, ds) at the iterate. */
static double primal_to_boundary(Run *r, const double *dw, const double *ds, double tau) {
    const ipm_problem *p = r->p;
    gaps(r, r->w, r->dl, r->du);
    double a = to_boundary(r->dl, dw, p->idx_l, 1.0, p->n_l, tau);
    a = py_min(a, to_boundary(r->du, dw, p->idx_u, -1.0, p->n_u, tau));
    return py_min(a, to_boundary(r->s, ds, NULL, 1.0, p->n_in, tau));
}

/* A trial point w + alpha dw, s + alpha ds with the fixed variables at their values. */
static void trial(Run *r, double alpha, const double *dw, const double *ds) {
    const ipm_problem *p = r->p;
    for (int i = 0; i < p->n_w; i++) r->w_t[i] = r->w[i] + alpha * dw[i];
    for (int i = 0; i < p->n_in; i++) r->s_t[i] = r->s[i] + alpha * ds[i];
    for (int i = 0; i < p->n_fix; i++) r->w_t[p->idx_fix[i]] = r->fixed_value[i];
}

/* _acceptable: the filter's verdict on a trial point (1 accepted, 0 rejected); an accepted
 * h-type step augments the filter. */
static int acceptable(Run *r, double th, double ph, double alpha, double phi0, double dphi,
                      double theta, double theta_max, double theta_min) {
    const ipm_constants *c = r->c;
    if (!(th <= theta_max && isfinite(ph))) return 0;
    int switching =
        dphi < 0.0 && alpha * pow(-dphi, c->s_phi) > c->delta_switch * pow(theta, c->s_theta);
    int f_type = theta <= theta_min && switching;
    int ok;
    if (f_type)
        ok = ph <= phi0 + c->eta_phi * alpha * dphi;
    else
        ok = th <= (1.0 - c->gamma_theta) * theta || ph <= phi0 - c->gamma_phi * theta;
    if (!ok) return 0;
    for (int i = 0; i < r->n_filt; i++)
        if (!(th < r->filt[2 * i] || ph < r->filt[2 * i + 1])) return 0;
    if (!f_type) {
        if (r->n_filt == r->cap_filt) {
            int cap = r->cap_filt ? 2 * r->cap_filt : 16;
            double *grown = realloc(r->filt, sizeof(double) * 2 * (size_t)cap);
            if (!grown) return r->oom = 1, 0; /* out of memory: the line search stops */
            r->filt = grown, r->cap_filt = cap;
        }
        r->filt[2 * r->n_filt] = (1.0 - c->gamma_theta) * theta;
        r->filt[2 * r->n_filt + 1] = phi0 - c->gamma_phi * theta;
        r->n_filt++;
    }
    return 1;
}

/* _second_order: IPOPT's second-order correction of a rejected full step (the trial point is in
 * w_t, s_t, g_t); 1 with the accepted point in w_t, s_t and its step length in *a_out. */
static int second_order(Run *r, double alpha, double phi0, double dphi, double theta, double mu,
                        double theta_max, double theta_min, double *a_out) {
    const ipm_problem *p = r->p;
    const ipm_constants *c = r->c;
    residual(r, r->g, r->s, r->res);
    residual(r, r->g_t, r->s_t, r->tmp);
    for (int i = 0; i < p->n_g; i++) r->res_c[i] = alpha * r->res[i] + r->tmp[i];
    double theta_prev = theta_of(r, r->g_t, r->s_t);
    for (int k = 0; k < c->soc_max; k++) {
        if (step(r, mu, r->res_c, r->dw_c, r->ds_c, 0, 0) != 0) return 0;
        double a_soc = primal_to_boundary(r, r->dw_c, r->ds_c, r->tau);
        trial(r, a_soc, r->dw_c, r->ds_c);
        if (values(r, r->w_t, &r->f_t, r->g_t) != 0) return 0; /* a failed evaluation ends it */
        double th = theta_of(r, r->g_t, r->s_t), ph = phi_of(r, r->f_t, r->w_t, r->s_t, mu);
        if (acceptable(r, th, ph, alpha, phi0, dphi, theta, theta_max, theta_min)) {
            *a_out = a_soc;
            return 1;
        }
        if (r->oom || th > c->soc_kappa * theta_prev) return 0;
        theta_prev = th;
        residual(r, r->g_t, r->s_t, r->tmp);
        for (int i = 0; i < p->n_g; i++) r->res_c[i] = a_soc * r->res_c[i] + r->tmp[i];
    }
    return 0;
}

/* _line_search: the filter line search; 1 with the accepted point in w_t, s_t and its step
 * length in *alpha_out, 0 below the smallest step. */
static int line_search(Run *r, double a_max, double mu, double phi0, double dphi, double theta,
                       double theta_max, double theta_min, double *alpha_out) {
    const ipm_constants *c = r->c;
    double a_min;
    if (dphi < 0.0) {
        double m = py_min(c->gamma_theta, c->gamma_phi * theta / -dphi);
        m = py_min(m, c->delta_switch * pow(theta, c->s_theta) / pow(-dphi, c->s_phi));
        a_min = c->gamma_alpha * m;
    } else {
        a_min = c->gamma_alpha * c->gamma_theta;
    }
    double alpha = a_max;
    int first = 1;
    while (alpha >= a_min) {
        trial(r, alpha, r->dw, r->ds);
        if (values(r, r->w_t, &r->f_t, r->g_t) == 0) {
            double th = theta_of(r, r->g_t, r->s_t), ph = phi_of(r, r->f_t, r->w_t, r->s_t, mu);
            if (acceptable(r, th, ph, alpha, phi0, dphi, theta, theta_max, theta_min)) {
                *alpha_out = alpha;
                return 1;
            }
            if (r->oom) return 0;
            if (first && th >= theta &&
                second_order(r, alpha, phi0, dphi, theta, mu, theta_max, theta_min, alpha_out))
                return 1;
            if (r->oom) return 0;
        }
        first = 0;
        alpha *= c->backtrack;
    }
    return 0;
}

/* _safeguard: each bound multiplier within KAPPA_SIGMA of mu / slack (np.clip). */
static void clip_to(double *z, const double *gap, int n, double mu, double ks) {
    for (int i = 0; i < n; i++)
        z[i] = np_minimum(np_maximum(z[i], mu / (ks * gap[i])), ks * mu / gap[i]);
}

static void safeguard(Run *r, double mu) {
    const ipm_problem *p = r->p;
    gaps(r, r->w, r->dl, r->du);
    clip_to(r->zl, r->dl, p->n_l, mu, r->c->kappa_sigma);
    clip_to(r->zu, r->du, p->n_u, mu, r->c->kappa_sigma);
    clip_to(r->v, r->s, p->n_in, mu, r->c->kappa_sigma);
}

/* _least_squares_y: the equality multipliers minimising the dual infeasibility for the start's
 * bound and slack multipliers (the Riccati solve of [[I, J_E'], [J_E, 0]]), zero where they are
 * not finite or exceed y_init_max; the fixed variables' multipliers with them. 0, or
 * IPM_INVALID_NUMBER / IPM_STOPPED-by-poll from the evaluation. */
static int least_squares_y(Run *r) {
    const ipm_problem *p = r->p;
    memset(r->lam, 0, sizeof(double) * (size_t)p->n_g);
    for (int i = 0; i < p->n_in; i++) r->lam[p->idx_in[i]] = -r->v[i];
    if (poll(r)) return IPM_STOPPED;
    if (derivatives(r) != 0) return IPM_INVALID_NUMBER;
    gather(r, 3, r->GI);
    for (int i = 0; i < p->n_in; i++) r->xi[i] = -r->v[i];
    plus_jac_i_t(r, r->grad_f, r->xi, r->rhs);
    for (int i = 0; i < p->n_l; i++) r->rhs[p->idx_l[i]] -= r->zl[i];
    for (int i = 0; i < p->n_u; i++) r->rhs[p->idx_u[i]] += r->zu[i];
    memset(r->H, 0, sizeof(double) * (size_t)p->n_H); /* the steps' gathers refill it */
    gather(r, 1, r->AB), gather(r, 2, r->CD);
    memset(r->b, 0, sizeof(double) * (size_t)p->n_gap);
    memset(r->e, 0, sizeof(double) * (size_t)p->n_e);
    memset(r->sig_s, 0, sizeof(double) * (size_t)p->n_in);
    for (int i = 0; i < p->n_w; i++) r->sig_w[i] = 1.0;
    double t0 = cpu_now();
    r->n_kkt++, r->n_factor++;
    int st = ric_ws_solve(r->ws, r->H, r->rhs, r->AB, r->b, r->CD, r->e, r->GI, r->sig_s,
                          r->sig_w, 0.0, r->c->rank_rtol, r->c->rank_atol, r->z, r->pi, r->mu_rows);
    r->kkt_s += cpu_now() - t0;
    if (st == -1) return r->oom = 1, IPM_OUT_OF_MEMORY;
    if (st != 0) return 0; /* y stays zero */
    double *y = r->dy;
    memset(y, 0, sizeof(double) * (size_t)p->n_g);
    for (int i = 0; i < p->n_gap; i++) y[p->gap_rows[i]] = r->pi[i];
    for (int i = 0; i < p->n_e; i++)
        if (p->mu_row[i] >= 0) y[p->mu_row[i]] = r->mu_rows[i];
    double big = 0.0;
    for (int i = 0; i < p->n_g; i++) {
        if (!isfinite(y[i])) return 0;
        if (fabs(y[i]) > big) big = fabs(y[i]);
    }
    if (big > r->c->y_init_max) return 0;
    memcpy(r->y, y, sizeof(double) * (size_t)p->n_g);
    for (int i = 0, j = 0; i < p->n_e; i++)
        if (p->mu_row[i] < 0) r->fixed_mult[j++] = r->mu_rows[i];
    return 0;
}

/* _start: the start point, pushed inside the bounds, and its multipliers. On entry w holds x0;
 * leaves the start's values in f_t, g_t. */
static int start(Run *r) {
    const ipm_problem *p = r->p;
    const ipm_options *o = r->o;
    double *w = r->w;
    for (int i = 0; i < p->n_l; i++) {
        int j = p->idx_l[i];
        double span = r->is_u[j] ? r->hi[j] - r->lo[j] : INFINITY;
        double push =
            np_minimum(o->bound_push * np_maximum(1.0, fabs(r->lo[j])), o->bound_frac * span);
        w[j] = np_maximum(w[j], r->lo[j] + push);
    }
    for (int i = 0; i < p->n_u; i++) {
        int j = p->idx_u[i];
        double span = r->is_l[j] ? r->hi[j] - r->lo[j] : INFINITY;
        double push =
            np_minimum(o->bound_push * np_maximum(1.0, fabs(r->hi[j])), o->bound_frac * span);
        w[j] = np_minimum(w[j], r->hi[j] - push);
    }
    for (int i = 0; i < p->n_fix; i++) w[p->idx_fix[i]] = r->fixed_value[i];
    if (values(r, w, &r->f_t, r->g_t) != 0) return IPM_INVALID_NUMBER;
    for (int i = 0; i < p->n_in; i++)
        r->s[i] = np_maximum(r->g_t[p->idx_in[i]] + p->row_relax, o->bound_push);
    double mu = o->mu_init;
    gaps(r, w, r->dl, r->du);
    if (!o->duals) {
        for (int i = 0; i < p->n_l; i++) r->zl[i] = o->warm ? mu / r->dl[i] : 1.0;
        for (int i = 0; i < p->n_u; i++) r->zu[i] = o->warm ? mu / r->du[i] : 1.0;
        for (int i = 0; i < p->n_in; i++) r->v[i] = o->warm ? mu / r->s[i] : 1.0;
    }
    memset(r->y, 0, sizeof(double) * (size_t)p->n_g);
    if (o->duals || o->least_squares_y) return least_squares_y(r);
    return 0;
}

/* _take_step: the next iterate along the step in dw, ds, dy, dzl, dzu, dv (fraction to the
 * boundary, filter line search), in place; 0 where the line search finds no acceptable point. */
static int take_step(Run *r, double mu, double e_0, double theta_max, double theta_min) {
    const ipm_problem *p = r->p;
    double tau = py_max(r->c->tau_min, 1.0 - (r->free_mode ? e_0 : mu));
    double a_max = primal_to_boundary(r, r->dw, r->ds, tau);
    double a_z = to_boundary(r->zl, r->dzl, NULL, 1.0, p->n_l, tau);
    a_z = py_min(a_z, to_boundary(r->zu, r->dzu, NULL, 1.0, p->n_u, tau));
    a_z = py_min(a_z, to_boundary(r->v, r->dv, NULL, 1.0, p->n_in, tau));
    r->tau = tau;
    double phi0 = phi_of(r, r->f, r->w, r->s, mu);
    double gdw = 0.0;
    for (int i = 0; i < p->n_w; i++) gdw += r->grad_b[i] * r->dw[i];
    for (int i = 0; i < p->n_in; i++) r->tmp[i] = r->ds[i] / r->s[i];
    double dphi = gdw - mu * psum(r->tmp, p->n_in);
    double theta = theta_of(r, r->g, r->s);
    double alpha;
    if (!line_search(r, a_max, mu, phi0, dphi, theta, theta_max, theta_min, &alpha)) return 0;
    for (int i = 0; i < p->n_fix; i++)
        r->fixed_mult[i] += alpha * (r->fixed_step[i] - r->fixed_mult[i]);
    memcpy(r->w, r->w_t, sizeof(double) * (size_t)p->n_w);
    memcpy(r->s, r->s_t, sizeof(double) * (size_t)p->n_in);
    for (int i = 0; i < p->n_g; i++) r->y[i] += alpha * r->dy[i];
    for (int i = 0; i < p->n_l; i++) r->zl[i] += a_z * r->dzl[i];
    for (int i = 0; i < p->n_u; i++) r->zu[i] += a_z * r->dzu[i];
    for (int i = 0; i < p->n_in; i++) r->v[i] += a_z * r->dv[i];
    safeguard(r, mu);
    return 1;
}

/* _monotone_mu: the barrier parameter a monotone phase of the adaptive mode starts from. */
static double monotone_mu(Run *r) {
    return py_min(py_max(r->c->adaptive_monotone_init * r->compl_avg, r->mu_min_a), r->mu_max_a);
}

/* _progress: whether (f, theta) is acceptable, with IPOPT's margin, to the progress filter. */
static int progress(Run *r, double f, double theta, double e_0) {
    double margin = r->c->filter_margin_fact * py_min(r->c->filter_max_margin, e_0);
    for (int i = 0; i < r->n_prog; i++)
        if (!(f + margin < r->prog[2 * i] || theta + margin < r->prog[2 * i + 1])) return 0;
    return 1;
}

/* The steps' parts the quality function reads, stacked as it stacks them: the primal one
 * (dw at the lower bounds, -dw at the upper ones, ds) and the dual one (dzl, dzu, dv). */
static void stack_step(Run *r, const double *dw, const double *ds, const double *dzl,
                       const double *dzu, const double *dv, double *primal, double *dual) {
    const ipm_problem *p = r->p;
    int nl = p->n_l, nu = p->n_u;
    for (int i = 0; i < nl; i++) primal[i] = dw[p->idx_l[i]], dual[i] = dzl[i];
    for (int i = 0; i < nu; i++) primal[nl + i] = -dw[p->idx_u[i]], dual[nl + i] = dzu[i];
    for (int i = 0; i < p->n_in; i++) primal[nl + nu + i] = ds[i], dual[nl + nu + i] = dv[i];
}

/* to_boundary's value from the first minimum m of its candidates and whether one was NaN. */
static double boundary_step(double m, int nan_seen) { return nan_seen ? 1.0 : py_min(1.0, m); }

/* _quality's q(sigma): the predicted KKT error of the step aff + sigma cen. The two steps to
 * the boundary are to_boundary's on (q_gap, q_dp) and (q_mult, q_dd), in one pass with the
 * steps themselves: the same candidates -tau x / d (numerators made once per oracle call) in
 * the same order, so the same first minimum (a NaN among them gives 1, as to_boundary's). */
static double quality(Run *r, double sigma) {
    const ipm_problem *p = r->p;
    int nz = p->n_l + p->n_u + p->n_in, nan_p = 0, nan_d = 0;
    const double *ap = r->aff_p, *cp = r->cen_p, *ad = r->aff_d, *cd = r->cen_d;
    const double *lim_p = r->q_lim_gap, *lim_d = r->q_lim_mult;
    double *dp = r->q_dp, *dd = r->q_dd, m_p = INFINITY, m_d = INFINITY;
    for (int i = 0; i < nz; i++) {
        double sp = ap[i] + sigma * cp[i], sd = ad[i] + sigma * cd[i];
        dp[i] = sp, dd[i] = sd;
        if (sp < 0.0) {
            double a = lim_p[i] / sp;
            nan_p |= isnan(a);
            if (a < m_p) m_p = a;
        }
        if (sd < 0.0) {
            double a = lim_d[i] / sd;
            nan_d |= isnan(a);
            if (a < m_d) m_d = a;
        }
    }
    double a_p = boundary_step(m_p, nan_p), a_d = boundary_step(m_d, nan_d);
    for (int i = 0; i < nz; i++) {
        double t = (r->q_gap[i] + a_p * dp[i]) * (r->q_mult[i] + a_d * dd[i]);
        r->sq[i] = t * t;
    }
    double compl = nz ? psum(r->sq, nz) / (double)nz : 0.0;
    return pow(1.0 - a_d, 2.0) * r->dual_sq + pow(1.0 - a_p, 2.0) * r->primal_sq + compl;
}

/* _golden: IPOPT's golden-section search for q's minimiser on [lo, up] (q_up, q_lo: the ends'
 * values, negative where not evaluated). */
static double golden(Run *r, double up, double q_up, double lo, double q_lo) {
    const ipm_constants *c = r->c;
    double up_in = up, lo_in = lo, g = c->golden;
    double m1 = lo + g * (up - lo), m2 = lo + (1.0 - g) * (up - lo);
    double q1 = quality(r, m1), q2 = quality(r, m2);
    for (int k = 0; k < c->sigma_steps; k++) {
        if (up - lo < c->sigma_tol * up) break;
        if (q1 > q2) {
            lo = m1, q_lo = q1, m1 = m2, q1 = q2;
            m2 = lo + (1.0 - g) * (up - lo);
            q2 = quality(r, m2);
        } else {
            up = m2, q_up = q2, m2 = m1, q2 = q1;
            m1 = lo + g * (up - lo);
            q1 = quality(r, m1);
        }
    }
    double sigma = q1 < q2 ? m1 : m2, best = q1 < q2 ? q1 : q2;
    if (up == up_in) {
        double end_q = q_up < 0.0 ? quality(r, up) : q_up;
        if (end_q < best) sigma = up;
    } else if (lo == lo_in) {
        double end_q = q_lo < 0.0 ? quality(r, lo) : q_lo;
        if (end_q < best) sigma = lo;
    }
    return sigma;
}

/* _quality_mu: IPOPT's quality-function oracle; its mu in *mu and its step in dw, ds, dy, dzl,
 * dzu, dv, grad_b, fixed_step. 0, 1 (a step failed) or IPM_OUT_OF_MEMORY. */
static int quality_mu(Run *r, double tau, double *mu) {
    const ipm_problem *p = r->p;
    const ipm_constants *c = r->c;
    size_t nw = (size_t)p->n_w, ng = (size_t)p->n_g, ni = (size_t)p->n_in;
    double avg = r->compl_avg;
    residual(r, r->g, r->s, r->res);
    int rc = step(r, 0.0, r->res, r->dw, r->ds, 1, 0);
    if (rc != 0) return rc;
    memcpy(r->dw_a, r->dw, sizeof(double) * nw), memcpy(r->ds_a, r->ds, sizeof(double) * ni);
    memcpy(r->dy_a, r->dy, sizeof(double) * ng), memcpy(r->dv_a, r->dv, sizeof(double) * ni);
    memcpy(r->dzl_a, r->dzl, sizeof(double) * (size_t)p->n_l);
    memcpy(r->dzu_a, r->dzu, sizeof(double) * (size_t)p->n_u);
    memcpy(r->grad_b_a, r->grad_b, sizeof(double) * nw);
    memcpy(r->fixed_a, r->fixed_step, sizeof(double) * (size_t)p->n_fix);
    rc = step(r, avg, r->res, r->dw, r->ds, 1, 1);
    if (rc != 0) return rc;
    /* the centring step, cen = step(avg) - aff, in place */
    for (size_t i = 0; i < nw; i++) r->dw[i] -= r->dw_a[i], r->grad_b[i] -= r->grad_b_a[i];
    for (size_t i = 0; i < ni; i++) r->ds[i] -= r->ds_a[i], r->dv[i] -= r->dv_a[i];
    for (size_t i = 0; i < ng; i++) r->dy[i] -= r->dy_a[i];
    for (int i = 0; i < p->n_l; i++) r->dzl[i] -= r->dzl_a[i];
    for (int i = 0; i < p->n_u; i++) r->dzu[i] -= r->dzu_a[i];
    for (int i = 0; i < p->n_fix; i++) r->fixed_step[i] -= r->fixed_a[i];
    gaps(r, r->w, r->dl, r->du);
    int nl = p->n_l, nu = p->n_u;
    for (int i = 0; i < nl; i++) r->q_gap[i] = r->dl[i], r->q_mult[i] = r->zl[i];
    for (int i = 0; i < nu; i++) r->q_gap[nl + i] = r->du[i], r->q_mult[nl + i] = r->zu[i];
    for (int i = 0; i < p->n_in; i++)
        r->q_gap[nl + nu + i] = r->s[i], r->q_mult[nl + nu + i] = r->v[i];
    stack_step(r, r->dw_a, r->ds_a, r->dzl_a, r->dzu_a, r->dv_a, r->aff_p, r->aff_d);
    stack_step(r, r->dw, r->ds, r->dzl, r->dzu, r->dv, r->cen_p, r->cen_d);
    for (int i = 0; i < nl + nu + p->n_in; i++)
        r->q_lim_gap[i] = -tau * r->q_gap[i], r->q_lim_mult[i] = -tau * r->q_mult[i];
    double one_minus = 1.0 - py_max(1e-4, c->sigma_tol), sigma;
    double q_1 = quality(r, 1.0), q_1m = quality(r, one_minus);
    if (q_1m > q_1) {
        double up = py_min(c->sigma_max, r->mu_max_a / avg), lo = 1.0;
        sigma = lo >= up ? up : golden(r, up, -1.0, lo, q_1);
    } else {
        double lo = py_max(c->sigma_min, r->mu_min_a / avg);
        double up = py_min(py_max(lo, one_minus), r->mu_max_a / avg);
        sigma = lo >= up ? lo : golden(r, up, q_1m, lo, -1.0);
    }
    *mu = py_min(py_max(sigma * avg, r->mu_min_a), r->mu_max_a);
    double f = *mu / avg; /* the step of mu: aff + (mu / avg) cen */
    for (size_t i = 0; i < nw; i++)
        r->dw[i] = r->dw_a[i] + f * r->dw[i], r->grad_b[i] = r->grad_b_a[i] + f * r->grad_b[i];
    for (size_t i = 0; i < ni; i++)
        r->ds[i] = r->ds_a[i] + f * r->ds[i], r->dv[i] = r->dv_a[i] + f * r->dv[i];
    for (size_t i = 0; i < ng; i++) r->dy[i] = r->dy_a[i] + f * r->dy[i];
    for (int i = 0; i < p->n_l; i++) r->dzl[i] = r->dzl_a[i] + f * r->dzl[i];
    for (int i = 0; i < p->n_u; i++) r->dzu[i] = r->dzu_a[i] + f * r->dzu[i];
    for (int i = 0; i < p->n_fix; i++) r->fixed_step[i] = r->fixed_a[i] + f * r->fixed_step[i];
    return 0;
}

/* _barrier (adaptive): IPOPT's free mode while the iterates make progress, a monotone phase
 * otherwise; *mu in and out; *have_step: the oracle left its step. 0, 1 or IPM_OUT_OF_MEMORY. */
static int barrier_adaptive(Run *r, double *mu, double e_mu, double e_0, int *have_step) {
    const ipm_constants *c = r->c;
    if (!isfinite(r->mu_max_a)) r->mu_max_a = c->mu_max_fact * r->compl_avg;
    double theta = theta_of(r, r->g, r->s);
    if (progress(r, r->f, theta, e_0)) {
        r->free_mode = 1;
        if (r->n_prog == r->cap_prog) {
            int cap = r->cap_prog ? 2 * r->cap_prog : 16;
            double *grown = realloc(r->prog, sizeof(double) * 2 * (size_t)cap);
            if (!grown) return r->oom = 1, IPM_OUT_OF_MEMORY;
            r->prog = grown, r->cap_prog = cap;
        }
        r->prog[2 * r->n_prog] = r->f, r->prog[2 * r->n_prog + 1] = theta;
        r->n_prog++;
    } else if (r->free_mode) {
        r->free_mode = 0;
        *mu = monotone_mu(r);
    } else if (e_mu <= c->kappa_eps * *mu) {
        *mu = py_max(py_min(c->kappa_mu * *mu, pow(*mu, c->theta_mu)), r->mu_min_a);
    }
    if (!r->free_mode || r->compl_avg <= 0.0) return 0;
    *have_step = 1;
    return quality_mu(r, py_max(c->tau_min, 1.0 - e_0), mu);
}

/* The iteration after the start (_Run.solve's loop); returns the status. */
static int iterate(Run *r, double cpu0, int *it_out) {
    const ipm_problem *p = r->p;
    const ipm_options *o = r->o;
    const ipm_constants *c = r->c;
    double mu = o->mu_init;
    /* The start's values are the iterate's (ipm.py evaluates them twice). */
    double theta0 = theta_of(r, r->g_t, r->s);
    double theta_max = c->theta_max_factor * py_max(1.0, theta0);
    double theta_min = c->theta_min_factor * py_max(1.0, theta0);
    int status = IPM_MAX_ITER, it = 0;
    for (;;) {
        if (poll(r)) break;
        memcpy(r->lam, r->y, sizeof(double) * (size_t)p->n_g);
        for (int i = 0; i < p->n_in; i++) r->lam[p->idx_in[i]] = -r->v[i];
        if (poll(r)) break;
        int rc = derivatives(r);
        if (rc != 0) {
            status = IPM_INVALID_NUMBER;
            break;
        }
        double e_mu, e_0;
        errors(r, mu, &e_mu, &e_0);
        if (o->print_level) {
            printf("%4d f %.10e E0 %.2e mu %.1e delta %.1e\n", it, r->f, e_0, mu, r->delta_last);
            fflush(stdout);
        }
        if (e_0 <= o->tol) {
            status = IPM_SUCCEEDED;
            break;
        }
        if (it >= o->max_iter) break;
        if (cpu_now() - cpu0 > o->max_cpu_s) {
            status = IPM_MAX_CPU;
            break;
        }
        double mu_new = mu;
        int have_step = 0;
        rc = 0;
        if (o->adaptive)
            rc = barrier_adaptive(r, &mu_new, e_mu, e_0, &have_step);
        else
            mu_new = barrier(r, mu, e_mu);
        if (mu_new != mu || r->free_mode) mu = mu_new, r->n_filt = 0;
        if (rc == 0 && !have_step) {
            residual(r, r->g, r->s, r->res);
            rc = step(r, mu, r->res, r->dw, r->ds, 1, 0);
        }
        if (rc != 0) {
            status = rc == 1 ? IPM_STEP_FAILED : IPM_OUT_OF_MEMORY;
            break;
        }
        int moved = take_step(r, mu, e_0, theta_max, theta_min);
        if (!moved && r->free_mode) { /* free mode's step failed: a monotone phase */
            r->free_mode = 0, r->n_filt = 0;
            mu = monotone_mu(r);
            residual(r, r->g, r->s, r->res);
            rc = step(r, mu, r->res, r->dw, r->ds, 1, 0);
            if (rc == IPM_OUT_OF_MEMORY) {
                status = rc;
                break;
            }
            moved = rc == 0 && take_step(r, mu, e_0, theta_max, theta_min);
        }
        if (!moved) {
            status = IPM_RESTORATION_FAILED;
            break;
        }
        it++;
    }
    *it_out = it;
    return status;
}

/* Point the run's scratch arrays into `base` (NULL: only count); returns the doubles needed. */
static size_t carve(Run *r, double *base) {
    const ipm_problem *p = r->p;
    size_t nw = (size_t)p->n_w, ng = (size_t)p->n_g, ni = (size_t)p->n_in;
    size_t nl = (size_t)p->n_l, nu = (size_t)p->n_u, ngap = (size_t)p->n_gap, ne = (size_t)p->n_e;
    size_t nmax = nw + ng + ni + nl + nu + 1, at = 0;
#define TAKE(ptr, n) (ptr = base ? base + at : NULL, at += (n))
    TAKE(r->g, ng), TAKE(r->grad_f, nw), TAKE(r->jt_y, nw), TAKE(r->raw, (size_t)p->n_raw);
    TAKE(r->w_t, nw), TAKE(r->g_t, ng), TAKE(r->s_t, ni);
    TAKE(r->dw, nw), TAKE(r->ds, ni), TAKE(r->dy, ng), TAKE(r->dzl, nl), TAKE(r->dzu, nu);
    TAKE(r->dv, ni), TAKE(r->grad_b, nw), TAKE(r->dw_c, nw), TAKE(r->ds_c, ni);
    TAKE(r->fixed_step, (size_t)p->n_fix), TAKE(r->res, ng), TAKE(r->res_c, ng);
    TAKE(r->tmp, nmax), TAKE(r->xi, nmax), TAKE(r->lam, ng), TAKE(r->dl, nl), TAKE(r->du, nu);
    TAKE(r->rhs, nw), TAKE(r->b, ngap), TAKE(r->e, ne);
    TAKE(r->sig_s, ni), TAKE(r->sig_w, nw), TAKE(r->z, nw), TAKE(r->pi, ngap);
    TAKE(r->mu_rows, ne);
    size_t nz = nl + nu + ni;
    TAKE(r->dw_a, nw), TAKE(r->ds_a, ni), TAKE(r->dy_a, ng), TAKE(r->dzl_a, nl);
    TAKE(r->dzu_a, nu), TAKE(r->dv_a, ni), TAKE(r->grad_b_a, nw);
    TAKE(r->fixed_a, (size_t)p->n_fix), TAKE(r->sq, nmax);
    TAKE(r->q_gap, nz), TAKE(r->q_mult, nz), TAKE(r->aff_p, nz), TAKE(r->aff_d, nz);
    TAKE(r->cen_p, nz), TAKE(r->cen_d, nz), TAKE(r->q_dp, nz), TAKE(r->q_dd, nz);
    TAKE(r->q_lim_gap, nz), TAKE(r->q_lim_mult, nz);
    TAKE(r->lo, nw), TAKE(r->hi, nw), TAKE(r->fixed_value, (size_t)p->n_fix);
#undef TAKE
    return at;
}

/* A kept workspace: what solves of one structure share (ipm_ws_new / ipm_ws_free; one solve at
 * a time). `shape` and `gat` are the structure it is made for (by the arrays' addresses and the
 * sizes: optimize/ipm_c.py keeps one per structure, whose arrays live as long as it does). */
struct ipm_ws {
    int made; /* 0: nothing allocated (new, or after a failed ipm_ws_fit) */
    int N, n_w, n_g, n_raw, n_in, n_blocks[4];
    const int *shape[4], *gat[4];
    ric_ws *ric;
    /* H, AB, CD, GI: only their gathered entries are ever written (the rest stay zero from the
     * allocation: structurally zero), each solve's gathers before any read */
    double *blocks;
    int *offs;              /* w_off, i_off, gi_off (Run's) */
    int *gathers;           /* Run's gather_dst and gather_src, block by block */
    int n_gather[4];
    unsigned char *masks;   /* is_l, is_u, is_fix (set per call) */
    double *scratch;        /* carve()'s arrays, zeroed per call */
    size_t cap;             /* doubles in scratch */
    double *filt, *prog;    /* the filters' room, grown as needed */
    int cap_filt, cap_prog;
};
typedef struct ipm_ws ipm_ws;

ipm_ws *ipm_ws_new(void) { return calloc(1, sizeof(ipm_ws)); }

/* Free what the structure made (the workspace itself stays, empty). */
static void ws_release(ipm_ws *ws) {
    if (ws->ric) ric_ws_free(ws->ric);
    free(ws->blocks), free(ws->offs), free(ws->gathers), free(ws->masks);
    ws->ric = NULL, ws->blocks = NULL, ws->offs = NULL, ws->gathers = NULL, ws->masks = NULL;
    ws->made = 0;
}

void ipm_ws_free(ipm_ws *ws) {
    if (!ws) return;
    ws_release(ws);
    free(ws->scratch), free(ws->filt), free(ws->prog);
    free(ws);
}

/* p's structure as a workspace records it: the stage shape's arrays, the gathers' arrays and
 * their sizes. */
static void structure_of(const ipm_problem *p, const int **shape, const int **gat, int *n) {
    shape[0] = p->nx, shape[1] = p->nu, shape[2] = p->ne, shape[3] = p->ni;
    gat[0] = p->gat_H, gat[1] = p->gat_AB, gat[2] = p->gat_CD, gat[3] = p->gat_GI;
    n[0] = p->n_H, n[1] = p->n_AB, n[2] = p->n_CD, n[3] = p->n_GI;
}

/* Whether ws is made for p's structure. */
static int ws_fits(const ipm_ws *ws, const ipm_problem *p) {
    const int *shape[4], *gat[4];
    int n[4];
    structure_of(p, shape, gat, n);
    if (!ws->made || ws->N != p->N || ws->n_w != p->n_w || ws->n_g != p->n_g ||
        ws->n_raw != p->n_raw || ws->n_in != p->n_in)
        return 0;
    for (int b = 0; b < 4; b++)
        if (ws->shape[b] != shape[b] || ws->gat[b] != gat[b] || ws->n_blocks[b] != n[b]) return 0;
    return 1;
}

/* The KKT blocks' gathers less their reads of raw's zero slot (Run.gather_*); 0 when out of
 * memory. */
static int make_gathers(ipm_ws *ws, const ipm_problem *p) {
    const int *gat[4] = {p->gat_H, p->gat_AB, p->gat_CD, p->gat_GI};
    int n[4] = {p->n_H, p->n_AB, p->n_CD, p->n_GI}, zero = p->n_raw - 2;
    size_t total = 0;
    for (int b = 0; b < 4; b++) {
        ws->n_gather[b] = 0;
        for (int i = 0; i < n[b]; i++) ws->n_gather[b] += gat[b][i] != zero;
        total += 2 * (size_t)ws->n_gather[b];
    }
    int *at = ws->gathers = malloc(sizeof(int) * (total + 1));
    if (!at) return 0;
    for (int b = 0; b < 4; b++) {
        int *dst = at, *src = at + ws->n_gather[b];
        for (int i = 0, j = 0; i < n[b]; i++)
            if (gat[b][i] != zero) dst[j] = i, src[j++] = gat[b][i];
        at += 2 * (size_t)ws->n_gather[b];
    }
    return 1;
}

/* Make ws for p's structure unless it is made for it; 0 when out of memory (ws then empty). */
static int ws_fit(ipm_ws *ws, const ipm_problem *p) {
    if (ws_fits(ws, p)) return 1;
    ws_release(ws);
    size_t nw = (size_t)p->n_w, n_blocks = (size_t)p->n_H + p->n_AB + p->n_CD + p->n_GI;
    ws->blocks = calloc(n_blocks + 1, sizeof(double));
    ws->offs = malloc(sizeof(int) * 3 * ((size_t)p->N + 2));
    ws->masks = malloc(3 * nw + 3);
    ws->ric = ric_ws_create(p->N, p->nx, p->nu, p->ne, p->ni);
    if (!ws->blocks || !ws->offs || !ws->masks || !ws->ric || !make_gathers(ws, p)) {
        ws_release(ws);
        return 0;
    }
    int *w_off = ws->offs, *i_off = w_off + p->N + 2, *gi_off = w_off + 2 * (p->N + 2);
    w_off[0] = i_off[0] = gi_off[0] = 0;
    for (int k = 0; k <= p->N; k++) {
        w_off[k + 1] = w_off[k] + p->nx[k] + p->nu[k];
        i_off[k + 1] = i_off[k] + p->ni[k];
        gi_off[k + 1] = gi_off[k] + p->ni[k] * (p->nx[k] + p->nu[k]);
    }
    structure_of(p, ws->shape, ws->gat, ws->n_blocks);
    ws->N = p->N, ws->n_w = p->n_w, ws->n_g = p->n_g, ws->n_raw = p->n_raw, ws->n_in = p->n_in;
    ws->made = 1;
    return 1;
}

/* ipm._Problem's relaxed bounds: each finite bound of a variable that is not fixed moved out by
 * bound_relax max(1, |bound|) (IPOPT's bound_relax_factor), the others as given; the fixed
 * variables' values are their lower bounds. */
static void relaxed_bounds(Run *r) {
    const ipm_problem *p = r->p;
    double br = r->c->bound_relax;
    memcpy(r->lo, p->lbx, sizeof(double) * (size_t)p->n_w);
    memcpy(r->hi, p->ubx, sizeof(double) * (size_t)p->n_w);
    for (int i = 0; i < p->n_l; i++) {
        int j = p->idx_l[i];
        r->lo[j] = p->lbx[j] - br * np_maximum(1.0, fabs(p->lbx[j]));
    }
    for (int i = 0; i < p->n_u; i++) {
        int j = p->idx_u[i];
        r->hi[j] = p->ubx[j] + br * np_maximum(1.0, fabs(p->ubx[j]));
    }
    for (int i = 0; i < p->n_fix; i++) r->fixed_value[i] = p->lbx[p->idx_fix[i]];
}

/* Point the run into ws (made for its structure): the scratch carved and zeroed (a run reads
 * what a fresh allocation would hold), this call's masks; 0 when out of memory. */
static int run_bind(Run *r, ipm_ws *ws) {
    const ipm_problem *p = r->p;
    size_t nw = (size_t)p->n_w, need = carve(r, NULL) + 1;
    if (need > ws->cap) {
        free(ws->scratch);
        ws->cap = 0;
        ws->scratch = malloc(sizeof(double) * need);
        if (!ws->scratch) return 0;
        ws->cap = need;
    }
    memset(ws->scratch, 0, sizeof(double) * need);
    carve(r, ws->scratch);
    double *blocks = ws->blocks;
    r->H = blocks, r->AB = r->H + p->n_H, r->CD = r->AB + p->n_AB, r->GI = r->CD + p->n_CD;
    r->ws = ws->ric;
    r->w_off = ws->offs, r->i_off = ws->offs + p->N + 2, r->gi_off = ws->offs + 2 * (p->N + 2);
    int *at = ws->gathers;
    for (int b = 0; b < 4; b++) {
        r->n_gather[b] = ws->n_gather[b];
        r->gather_dst[b] = at, r->gather_src[b] = at + ws->n_gather[b];
        at += 2 * (size_t)ws->n_gather[b];
    }
    memset(ws->masks, 0, 3 * nw + 3);
    r->is_l = ws->masks, r->is_u = ws->masks + nw + 1, r->is_fix = ws->masks + 2 * (nw + 1);
    for (int i = 0; i < p->n_fix; i++) r->is_fix[p->idx_fix[i]] = 1;
    for (int i = 0; i < p->n_l; i++) r->is_l[p->idx_l[i]] = 1;
    for (int i = 0; i < p->n_u; i++) r->is_u[p->idx_u[i]] = 1;
    r->filt = ws->filt, r->cap_filt = ws->cap_filt, r->prog = ws->prog, r->cap_prog = ws->cap_prog;
    relaxed_bounds(r);
    return 1;
}

/* RiccatiSolver.__call__'s multipliers of the last iterate, IPOPT's signs, stage layout:
 * lam_g = y with the inequality rows' -v; lam_x = (0 - zl) at the lower bounds, + zu at the
 * upper ones, the fixed variables' multipliers at theirs (numpy's operations, in its order). */
static void multipliers(const Run *r, double *lam_g, double *lam_x) {
    const ipm_problem *p = r->p;
    memcpy(lam_g, r->y, sizeof(double) * (size_t)p->n_g);
    for (int i = 0; i < p->n_in; i++) lam_g[p->idx_in[i]] = -r->v[i];
    memset(lam_x, 0, sizeof(double) * (size_t)p->n_w);
    for (int i = 0; i < p->n_l; i++) lam_x[p->idx_l[i]] -= r->zl[i];
    for (int i = 0; i < p->n_u; i++) lam_x[p->idx_u[i]] += r->zu[i];
    for (int i = 0; i < p->n_fix; i++) lam_x[p->idx_fix[i]] = r->fixed_mult[i];
}

/* One solve (ipm._Run.solve) in the kept workspace ws (NULL: one made and freed for this call),
 * meeting Python through hooks (NULL: none). In: x0 in w (n_w). Out: the last iterate in w, s
 * (n_in), y (n_g), zl (n_l), zu (n_u), v (n_in), the fixed variables' multipliers (n_fix), their
 * IPOPT-layout assembly lam_g (n_g) and lam_x (n_w) (multipliers()), and *res. Called with the
 * GIL held when hooks->save is given; returns with it held. */
int ipm_solve(const ipm_problem *p, const ipm_options *o, const ipm_constants *c,
              const ric_evaluator *ev, const ipm_hooks *hooks, ipm_ws *ws, double *w, double *s,
              double *y, double *zl, double *zu, double *v, double *fixed_mult, double *lam_g,
              double *lam_x, ipm_result *res) {
    double cpu0 = cpu_now();
    Run run;
    memset(&run, 0, sizeof run);
    Run *r = &run;
    r->p = p, r->o = o, r->c = c, r->ev = ev, r->hooks = hooks, r->last_poll = cpu0;
    r->w = w, r->s = s, r->y = y, r->zl = zl, r->zu = zu, r->v = v, r->fixed_mult = fixed_mult;
    r->f = NAN;
    r->free_mode = o->adaptive;
    r->mu_min_a = py_min(c->mu_min_adaptive, o->tol / (c->kappa_eps + 1.0));
    r->mu_max_a = INFINITY;
    memset(fixed_mult, 0, sizeof(double) * (size_t)p->n_fix);
    ipm_ws *own = ws ? NULL : ipm_ws_new();
    if (!ws) ws = own;
    if (hooks && hooks->save) r->gil = hooks->save();
    int it = 0, status;
    if (!ws || !ws_fit(ws, p) || !run_bind(r, ws)) {
        status = IPM_OUT_OF_MEMORY;
    } else {
        r->raw[p->n_raw - 1] = 1.0;
        status = start(r);
        if (status == 0) status = iterate(r, cpu0, &it);
        /* the filters' room stays with the workspace (Run's pointers: the last realloc's) */
        ws->filt = r->filt, ws->cap_filt = r->cap_filt;
        ws->prog = r->prog, ws->cap_prog = r->cap_prog;
    }
    multipliers(r, lam_g, lam_x);
    if (r->gil) hooks->restore(r->gil);
    if (r->oom) status = IPM_OUT_OF_MEMORY;
    if (r->stopped) status = IPM_STOPPED;
    res->f = r->f, res->kkt_s = r->kkt_s, res->eval_s = r->eval_s;
    res->iter_count = it, res->status = status, res->n_kkt = r->n_kkt;
    res->n_factor = r->n_factor, res->n_resolve = r->n_resolve;
    res->cpu_s = cpu_now() - cpu0;
    ipm_ws_free(own);
    return status;
}
