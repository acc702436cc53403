/* Riccati solve of a stage-structured KKT system (docs/optimize.md, "A solver of our own").
 *
 * Stages k = 0..N, each with variables z_k = [x_k; u_k] (nx_k + nu_k), minimise
 *   sum_k 1/2 z_k' Hb_k z_k + g_k' z_k
 * subject to   x_{k+1} = A_k x_k + B_k u_k + b_k          (k < N, multiplier pi_k)
 *              C_k x_k + D_k u_k + e_k = 0                 (ne_k rows, multiplier mu_k)
 * where Hb_k = H_k + diag(d_k) + delta I + G_k' diag(s_k) G_k (the barrier terms of an interior
 * point method: bound diagonals d_k, inequality rows G_k with weights s_k). Multipliers follow
 * the Lagrangian  L = cost + pi_k' (x_{k+1} - A_k x_k - B_k u_k - b_k) + mu_k' (C_k x_k + D_k u_k
 * + e_k), so  Hb z + g + M' y = 0  at the solution.
 *
 * Backward: the cost-to-go V_{k+1}(x) = 1/2 x' P x + p' x holds on G_{k+1} x + h_{k+1} = 0 (rows
 * a later stage could not satisfy with its own u). At stage k those rows, pulled through the
 * dynamics, join the stage's rows; Gaussian elimination of their u-part (row by row, each row's
 * largest remaining u entry its pivot) splits them into rank rows that fix part of u (eliminated
 * here), rows left with no u (passed back), and rows whose u part is small against their own
 * size (carried: eliminated here they would fix u by huge gains, the fixed touchdown state
 * through one short segment of a fine mesh). The rest of u minimises the reduced Hessian, which
 * must be positive definite (else the call returns k + 1: the caller raises delta, as IPOPT does
 * on a wrong inertia). x_0 is solved by the same step as a stage with no state. Forward: x, u,
 * then the multipliers stage by stage.
 *
 * Carried rows (docs/optimize.md, "The KKT kernel"): the cost-to-go gains their multipliers nu,
 * V_k(x, nu) = 1/2 x'P x + p'x + nu'(F x + f) - 1/2 nu' Psi nu, u = K [x; 1] + L nu, with
 * Psi += FcN S^-1 FcN' at each stage they pass (FcN: their u_N part). They are solved (folded:
 * V_k(x) = max over nu, P += F' Psi^-1 F, nu = Psi^-1 (F x + f) going forward) at the first
 * stage where Psi is well conditioned and the fold stiffens P little, at x_0 in any case, or one
 * stage after a reduced Hessian that fails without their curvature. Exact either way; Psi
 * positive definite holds their negative eigenvalues, so the inertia test is unchanged.
 *
 * The reduced Hessian is formed without the stage's dense Hessian of the cost-to-go: with T the
 * map from the reduced coordinates r = [x; u_N; 1] to z, it is T' (Hb T) + (M T)' P (M T) for
 * M = [A B], so Hb's zeros (the stage Lagrangian's Hessian is ~90 % zeros on the seed) are
 * skipped and the dynamics enter through the nx x nx matrix P only. Small products run over
 * contiguous rows of length nt = nx + nu_N + 1 (row-major scratch), which the compiler
 * vectorises.
 *
 * Iterative refinement (as IPOPT refines its linear solves): the KKT residual of the solution
 * is computed, and while it is large against the solution and the right-hand side a correction
 * is solved with the same matrices (a backward pass over the vectors only) and kept if the
 * residual falls. With the carried rows the seed's calls meet its ratio without a step at 25,
 * 250 and 400 stages; eliminating the touchdown rows at the last stage left residuals of 1e-3
 * and more at 250 stages, and 1-3 steps per call.
 *
 * Entry points: ric_solve (one call: workspace made and freed inside) and the workspace API
 * ric_ws_create / ric_ws_solve / ric_ws_free (a workspace sized once per stage shape, reused by
 * every solve of that shape; not to be shared by two threads at once).
 *
 * All matrices column-major (the scratch noted row-major). Built by optimize/riccati.py through
 * starship_mj/cbuild.py.
 */
#if defined(__GNUC__) && !defined(__clang__)
/* Vectorised loops do the same IEEE operations per element (no fast-math, no contraction). */
#pragma GCC optimize("O3")
#endif
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define RIC_AT(M, ld, i, j) ((M)[(size_t)(i) + (size_t)(j) * (size_t)(ld)])
#define RIC_NONFINITE (-2) /* a NaN or infinity in the blocks or the solution */
#define RIC_NO_FACTORS (-3) /* ric_ws_resolve without a successful ric_ws_solve before it */
#define RIC_NO_MEMORY (-4)  /* inside a stage's step (the entry points return -1) */

/* What the backward pass keeps of one stage (or of the virtual stage of x_0). */
typedef struct {
    int nx, nu, m, rank, nr;  /* state, control, stacked rows, their rank, rows passed back */
    int cap;                  /* rows W, perm and G have room for */
    double *W;                /* (m x (nz + 1), row-major) the stacked rows [D | C | e], then
                                 their LU in the D part */
    int *perm, *cperm, *zpos; /* (m) stack row of each pivot row, (nu) u of each column,
                                 (nz) position of each z in the order [x, u_B, u_N] */
    double *K;                /* (row-major nu x (nx + 1)) u = K [x; 1] */
    double *P, *p;            /* cost-to-go of x_k */
    double *G, *h;            /* (nr x nx), (nr): rows passed back */
    double *X, *MT, *S, *Hxu; /* kept for solves with another right-hand side: u_B = X r
                                 (row-major rank x nt), M T (nxn x nt), the Cholesky of S, and
                                 Hr[x, u_N] (row-major nx x nu_N) */
    int *hcol, *hrow, nnz;    /* the stage Hessian's nonzeros by column: rows hrow[hcol[j] ..
                                 hcol[j + 1]) of column j (nnz -1: none found yet) */
    unsigned char *hoff;      /* (nz x nz) 1 where that list has no entry, else 0 */
    double *hval;             /* (nnz) the Hessian's values on that list, as ric_pattern last
                                 read them: the later passes read these, not H's ~90 % zeros */
    double *rmax;             /* (m) each stacked row's largest |entry| in u and x, as stacked */
    int nn, nc, nco, ccap;    /* carried rows: new at this stage (W's last nn rows), all those of
                                 V_k (multipliers nu[0 .. nc): the later stages' first), those
                                 carried on to the stage before (nc, or 0: folded here), room */
    int fold, frank;          /* their multipliers are solved here (nu = Psi^-1 (F x + f)); the
                                 rank of Psi (x_0's: rows beyond it are dependent, nu 0) */
    double *F, *f, *L, *FcN;  /* V_k's nu' (F x + f) (row-major nc x nx, nc), u = K [x; 1] + L nu
                                 (row-major nu x nc), the carried rows' u_N part (row-major
                                 nc x nv, for another right-hand side) */
    double *Pf;               /* (nc x nc) where folded: the pivoted Cholesky of Psi */
    int *fperm;               /* (nc) its pivot order */
} RicStage;

/* Scratch shared by the stages (sized for the largest), and the stage shapes. */
typedef struct ric_ws {
    int N;
    int *nx, *nu, *ne, *ni; /* N + 1 each */
    size_t *oH, *og, *oAB, *ob, *oCD, *oe, *oGI, *osig; /* offsets of stage k's blocks */
    RicStage *st;                                           /* st[0]: x_0's, st[k + 1]: stage k */
    double *X, *Y, *Hr, *MT, *PMT, *S, *V, *Hb, *dd, *vec; /* X, MT, S: the stage's own */
    double *scratch; /* where Y .. vec live */
    double *res, *cor; /* refinement: the residual and the correction (z, pi, mu each) */
    int *tpos;    /* (nz) the reduced coordinate of each z position, or -1 for u_B */
    double *ybuf; /* 4 x ystride: the forward pass's multiplier vectors */
    int ystride;  /* >= the most stacked rows of a stage, + 1 */
    int factored; /* the last ric_ws_solve succeeded: ric_ws_resolve may reuse its factors */
    int pcap, ntmax;         /* room for carried rows; the longest r */
    double *Psi, *nuv;       /* (pcap x pcap) Psi's lower triangle as the backward pass sums it
                                 (the rows carried since the last fold), the multipliers nu */
    double *Fc, *Z;          /* scratch: a stage's carried rows in r (row-major pcap x ntmax),
                                 S^-1 FcN' (row-major nu x pcap) */
    int steps;               /* refinement steps of the last solve */
} ric_ws;

/* In-place lower Cholesky of S (n x n); 1, 0 when not positive definite, -1 on a NaN or an
 * infinity. */
static int ric_cholesky(int n, double *S) {
    for (int j = 0; j < n; j++) {
        double d = RIC_AT(S, n, j, j);
        for (int l = 0; l < j; l++) d -= RIC_AT(S, n, j, l) * RIC_AT(S, n, j, l);
        if (!(fabs(d) <= DBL_MAX)) return -1;
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        RIC_AT(S, n, j, j) = d;
        for (int i = j + 1; i < n; i++) {
            double s = RIC_AT(S, n, i, j);
            for (int l = 0; l < j; l++) s -= RIC_AT(S, n, i, l) * RIC_AT(S, n, j, l);
            RIC_AT(S, n, i, j) = s / d;
        }
    }
    return 1;
}

/* y[0..n) += a x[0..n) */
static inline void ric_axpy(int n, double a, const double *restrict x, double *restrict y) {
    for (int i = 0; i < n; i++) y[i] += a * x[i];
}

/* x' y with four partial sums (short dot products are latency-bound one sum at a time). */
static inline double ric_dot(int n, const double *restrict x, const double *restrict y) {
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int i = 0;
    for (; i + 4 <= n; i += 4) {
        s0 += x[i] * y[i], s1 += x[i + 1] * y[i + 1];
        s2 += x[i + 2] * y[i + 2], s3 += x[i + 3] * y[i + 3];
    }
    for (; i < n; i++) s0 += x[i] * y[i];
    return (s0 + s2) + (s1 + s3);
}

/* X (row-major n x c) <- S^-1 X with S = L L' from ric_cholesky(): a row at a time, so each entry
 * sees the operations of a column-by-column substitution in the same order. */
static void ric_chol_solve(int n, const double *L, int c, double *X) {
    for (int i = 0; i < n; i++) {
        double *xi = X + (size_t)i * c;
        for (int l = 0; l < i; l++) ric_axpy(c, -RIC_AT(L, n, i, l), X + (size_t)l * c, xi);
        for (int t = 0; t < c; t++) xi[t] /= RIC_AT(L, n, i, i);
    }
    for (int i = n - 1; i >= 0; i--) {
        double *xi = X + (size_t)i * c;
        for (int l = i + 1; l < n; l++) ric_axpy(c, -RIC_AT(L, n, l, i), X + (size_t)l * c, xi);
        for (int t = 0; t < c; t++) xi[t] /= RIC_AT(L, n, i, i);
    }
}

/* Room for m stacked rows in a stage (grows only for dependent rows beyond the usual count;
 * called before the stage's rows are written, so nothing is copied). 0 when out of memory, the
 * old room kept. */
static int ric_stage_reserve(RicStage *s, int m) {
    if (m <= s->cap) return 1;
    size_t nz = (size_t)(s->nx + s->nu), cap = (size_t)m;
    double *W = malloc(sizeof(double) * (cap * (nz + 1) + cap * ((size_t)s->nx + 2)));
    int *perm = malloc(sizeof(int) * (cap + (size_t)s->nu + nz));
    if (!W || !perm) {
        free(W), free(perm);
        return 0;
    }
    free(s->W), free(s->perm);
    s->W = W, s->perm = perm;
    s->cperm = s->perm + cap;
    s->zpos = s->cperm + s->nu;
    s->G = s->W + cap * (nz + 1);
    s->h = s->G + cap * (size_t)s->nx;
    s->rmax = s->h + cap;
    s->cap = m;
    return 1;
}

/* Room for nc carried rows in a stage (F, f, L, FcN: all written by each backward pass, so
 * nothing is copied). 0 when out of memory, the old room kept. */
static int ric_stage_reserve_carried(RicStage *s, int nc) {
    if (nc <= s->ccap) return 1;
    size_t c = (size_t)nc, x = (size_t)s->nx, u = (size_t)s->nu;
    double *F = malloc(sizeof(double) * (c * x + c + u * c + c * u + c * c + 1));
    int *perm = malloc(sizeof(int) * c);
    if (!F || !perm) {
        free(F), free(perm);
        return 0;
    }
    free(s->F), free(s->fperm);
    s->F = F, s->f = F + c * x, s->L = s->f + c, s->FcN = s->L + u * c, s->Pf = s->FcN + c * u;
    s->fperm = perm, s->ccap = nc;
    return 1;
}

/* Room for nc carried rows in the workspace: Psi's summed block (its first nc0 rows and columns,
 * the rows carried from later stages) is copied over. 0 when out of memory, the old room kept. */
static int ric_ws_reserve_carried(ric_ws *ws, int nc, int nc0) {
    if (nc <= ws->pcap) return 1;
    int cap = nc > 2 * ws->pcap ? nc : 2 * ws->pcap;
    size_t c = (size_t)cap, nt = (size_t)ws->ntmax;
    double *Psi = malloc(sizeof(double) * (c * c + c + c * nt + nt * c));
    if (!Psi) return 0;
    for (int j = 0; j < nc0; j++)
        memcpy(Psi + (size_t)j * c, ws->Psi + (size_t)j * ws->pcap, sizeof(double) * (size_t)nc0);
    free(ws->Psi);
    ws->Psi = Psi, ws->nuv = Psi + c * c, ws->Fc = ws->nuv + c, ws->Z = ws->Fc + c * nt, ws->pcap = cap;
    return 1;
}

static int ric_stage_init(RicStage *s, int nx, int nu, int nxn, int cap) {
    s->nx = nx, s->nu = nu, s->cap = 0, s->ccap = 0, s->nc = 0, s->nn = 0, s->nco = 0, s->fold = 0;
    s->W = NULL, s->perm = NULL, s->F = NULL, s->fperm = NULL;
    size_t x = (size_t)nx, u = (size_t)nu, nt = x + u + 1;
    size_t n = u * (x + 1) + x * (x + 1) + u * nt + (size_t)nxn * nt + u * u + x * u;
    s->K = malloc(sizeof(double) * (n + 1));
    if (!s->K) return 0;
    s->P = s->K + u * (x + 1);
    s->p = s->P + x * x;
    s->X = s->p + x;
    s->MT = s->X + u * nt;
    s->S = s->MT + (size_t)nxn * nt;
    s->Hxu = s->S + u * u;
    s->hcol = malloc(sizeof(int) * ((x + u) * (x + u) + x + u + 1));
    s->hoff = malloc((x + u) * (x + u) + 1);
    s->hval = malloc(sizeof(double) * ((x + u) * (x + u) + 1));
    s->nnz = -1;
    if (!s->hcol || !s->hoff || !s->hval) return 0;
    s->hrow = s->hcol + x + u + 1;
    return ric_stage_reserve(s, cap > 0 ? cap : 1);
}

void ric_ws_free(ric_ws *ws) {
    if (!ws) return;
    if (ws->st)
        for (int k = 0; k <= ws->N + 1; k++)
            free(ws->st[k].W), free(ws->st[k].perm), free(ws->st[k].K), free(ws->st[k].hcol),
                free(ws->st[k].hoff), free(ws->st[k].hval), free(ws->st[k].F), free(ws->st[k].fperm);
    free(ws->st), free(ws->nx), free(ws->oH), free(ws->scratch), free(ws->res), free(ws->tpos);
    free(ws->ybuf), free(ws->Psi);
    free(ws);
}

/* A workspace for the stage shape (nx, nu, ne, ni: N + 1 entries each); NULL when out of memory
 * or for a negative size. */
ric_ws *ric_ws_create(int N, const int *nx, const int *nu, const int *ne, const int *ni) {
    if (N < 0) return NULL;
    ric_ws *ws = calloc(1, sizeof(ric_ws));
    if (!ws) return NULL;
    size_t n1 = (size_t)N + 1;
    ws->N = N;
    ws->nx = malloc(sizeof(int) * 4 * n1);
    ws->oH = malloc(sizeof(size_t) * 8 * (n1 + 1));
    ws->st = calloc(n1 + 1, sizeof(RicStage));
    if (!ws->nx || !ws->oH || !ws->st) goto fail;
    ws->nu = ws->nx + n1, ws->ne = ws->nu + n1, ws->ni = ws->ne + n1;
    memcpy(ws->nx, nx, sizeof(int) * n1), memcpy(ws->nu, nu, sizeof(int) * n1);
    memcpy(ws->ne, ne, sizeof(int) * n1), memcpy(ws->ni, ni, sizeof(int) * n1);
    size_t *o = ws->oH;
    ws->og = o + (n1 + 1), ws->oAB = o + 2 * (n1 + 1), ws->ob = o + 3 * (n1 + 1);
    ws->oCD = o + 4 * (n1 + 1), ws->oe = o + 5 * (n1 + 1), ws->oGI = o + 6 * (n1 + 1);
    ws->osig = o + 7 * (n1 + 1);
    ws->oH[0] = ws->og[0] = ws->oAB[0] = ws->ob[0] = ws->oCD[0] = ws->oe[0] = ws->oGI[0] = ws->osig[0] = 0;
    int nzmax = 1;
    for (int j = 0; j <= N; j++) {
        if (nx[j] < 0 || nu[j] < 0 || ne[j] < 0 || ni[j] < 0) goto fail;
        size_t nzj = (size_t)(nx[j] + nu[j]), nxn = j < N ? (size_t)nx[j + 1] : 0;
        ws->oH[j + 1] = ws->oH[j] + nzj * nzj, ws->og[j + 1] = ws->og[j] + nzj;
        ws->oAB[j + 1] = ws->oAB[j] + nxn * nzj, ws->ob[j + 1] = ws->ob[j] + nxn;
        ws->oCD[j + 1] = ws->oCD[j] + (size_t)ne[j] * nzj, ws->oe[j + 1] = ws->oe[j] + (size_t)ne[j];
        ws->oGI[j + 1] = ws->oGI[j] + (size_t)ni[j] * nzj, ws->osig[j + 1] = ws->osig[j] + (size_t)ni[j];
        nzmax = (int)nzj > nzmax ? (int)nzj : nzmax;
        if (!ric_stage_init(&ws->st[j + 1], nx[j], nu[j], (int)nxn, ne[j] + (int)nxn)) goto fail;
    }
    if (!ric_stage_init(&ws->st[0], 0, nx[0], nx[0], nx[0])) goto fail;
    /* Scratch: Y (nz x nt), Hr (nt x nt), PMT (nx x nt), V (nu x nt), Hb (nz x nz), dd and vec
     * (nt each); nt <= nz + 1. */
    size_t nz = (size_t)nzmax, nt = nz + 1;
    size_t count = nz * nt + nt * nt + nz * nt + nz * nt + nz * nz + 2 * nt;
    ws->scratch = malloc(sizeof(double) * count);
    size_t total = ws->og[n1] + ws->ob[n1] + ws->oe[n1];
    ws->res = malloc(sizeof(double) * (2 * total + 1));
    ws->tpos = malloc(sizeof(int) * nt);
    if (!ws->scratch || !ws->res || !ws->tpos) goto fail;
    ws->cor = ws->res + total;
    ws->Y = ws->scratch, ws->Hr = ws->Y + nz * nt, ws->PMT = ws->Hr + nt * nt;
    ws->V = ws->PMT + nz * nt, ws->Hb = ws->V + nz * nt, ws->dd = ws->Hb + nz * nz;
    ws->vec = ws->dd + nt;
    ws->ntmax = (int)nt;
    return ws;
fail:
    ric_ws_free(ws);
    return NULL;
}

/* Rows i and j of W (length ld) swapped, with their stack indices and largest entries. */
static void ric_swap_rows(double *W, int *rp, double *rmax, int ld, int i, int j) {
    if (i == j) return;
    double *wi = W + (size_t)i * ld, *wj = W + (size_t)j * ld;
    for (int c = 0; c < ld; c++) {
        double t = wi[c];
        wi[c] = wj[c], wj[c] = t;
    }
    int t = rp[i];
    rp[i] = rp[j], rp[j] = t;
    double r = rmax[i];
    rmax[i] = rmax[j], rmax[j] = r;
}

/* Gaussian elimination of the stacked rows W (row-major m x (nz + 1): [D | C | e]) on their
 * u part D, row by row with column pivoting (each row's largest remaining u entry). A row whose
 * largest is below rtol times D's largest entry, or atol, has no u: it is set aside and passed
 * back. A row whose largest is below RIC_CARRY_RTOL times its own largest entry in u and x (as
 * stacked) would fix u by a gain of 1 / RIC_CARRY_RTOL or more: it is set aside and carried
 * (docs/optimize.md, "The KKT kernel"). Set-aside rows keep being reduced by the later pivots, so
 * at the end they have no part in the pivot columns. Rows with a zero in the pivot column are
 * skipped (the collocation rows are ~half zeros). Order at the end: [pivot rows (rank) | rows
 * without u (nr) | carried rows (nn)]. Sets rank, nr, nn, perm, cperm; 0, or RIC_NONFINITE when
 * D holds a NaN or an infinity. */
#define RIC_CARRY_RTOL 1e-1
static int ric_eliminate(RicStage *st, double rtol, double atol) {
    int nx = st->nx, nu = st->nu, m = st->m, nz = nx + nu, ld = nz + 1;
    double *W = st->W, *rmax = st->rmax;
    int *rp = st->perm, *cp = st->cperm;
    for (int i = 0; i < m; i++) rp[i] = i;
    for (int j = 0; j < nu; j++) cp[j] = j;
    double first = 0.0; /* the rank test is relative to D's largest entry */
    for (int i = 0; i < m; i++) {
        const double *wi = W + (size_t)i * ld;
        double row = 0.0;
        for (int j = 0; j < nz; j++) {
            double a = fabs(wi[j]);
            row = a > row ? a : row;
            if (j < nu) first = a > first ? a : first;
            if (a != a) return RIC_NONFINITE;
        }
        rmax[i] = row;
    }
    if (!(first <= DBL_MAX)) return RIC_NONFINITE;
    /* Rows [k, a) undecided, [a, b) without u, [b, m) carried. */
    int rank = 0, a = m, b = m;
    for (int k = 0; k < nu && k < a;) {
        double *wk = W + (size_t)k * ld;
        int jp = k;
        double best = -1.0;
        for (int j = k; j < nu; j++) {
            double v = fabs(wk[j]);
            if (v > best) best = v, jp = j;
        }
        if (best <= rtol * first || best <= atol) { /* no u: to the front of [a, b) */
            ric_swap_rows(W, rp, rmax, ld, k, a - 1);
            a--;
            continue;
        }
        if (best < RIC_CARRY_RTOL * rmax[k]) { /* carried: to the front of [b, m) */
            ric_swap_rows(W, rp, rmax, ld, k, b - 1); /* b - 1 <- k */
            if (a < b) ric_swap_rows(W, rp, rmax, ld, k, a - 1); /* the rows without u shift */
            a--, b--;
            continue;
        }
        if (jp != k) {
            for (int i = 0; i < m; i++) {
                double *wi = W + (size_t)i * ld, t = wi[k];
                wi[k] = wi[jp], wi[jp] = t;
            }
            int t = cp[k];
            cp[k] = cp[jp], cp[jp] = t;
        }
        double piv = wk[k];
        for (int i = k + 1; i < m; i++) {
            double *wi = W + (size_t)i * ld;
            if (wi[k] == 0.0) continue;
            double l = wi[k] / piv;
            wi[k] = l;
            ric_axpy(nz - k, -l, wk + k + 1, wi + k + 1);
        }
        rank++;
        k++;
    }
    st->rank = rank;
    /* A carried row the later pivots have left without u (its remainder below the rank test, or
     * no u column left) has none: it is passed back like the others. */
    for (int i = b; i < m; i++) {
        const double *wi = W + (size_t)i * ld;
        double left = 0.0;
        for (int j = rank; j < nu; j++) left = fabs(wi[j]) > left ? fabs(wi[j]) : left;
        if (left <= rtol * first || left <= atol) ric_swap_rows(W, rp, rmax, ld, i, b++);
    }
    st->nr = b - rank; /* the undecided rows left when the u columns ran out have no u */
    st->nn = m - b;
    return 0;
}

/* The stage's reduced coordinates r = [x; u_N; 1] (nt): X = -U11^-1 [C1 | U12 | e1] (row-major
 * rank x nt) gives u_B = X r; tpos maps each z position [x, u_B, u_N] to its coordinate (-1 for
 * u_B), zpos each z to its position. */
static void ric_reduced_map(const RicStage *st, ric_ws *ws, int nt) {
    int nx = st->nx, nu = st->nu, rank = st->rank, nv = nu - rank, nz = nx + nu, ld = nz + 1;
    double *X = ws->X;
    for (int i = 0; i < rank; i++) {
        const double *wi = st->W + (size_t)i * ld;
        double *xi = X + (size_t)i * nt;
        for (int t = 0; t < nx; t++) xi[t] = -wi[nu + t];
        for (int t = 0; t < nv; t++) xi[nx + t] = -wi[rank + t];
        xi[nt - 1] = -wi[nz];
    }
    for (int i = rank - 1; i >= 0; i--) { /* back substitution, a row of X at a time */
        const double *wi = st->W + (size_t)i * ld;
        double *xi = X + (size_t)i * nt;
        for (int r = i + 1; r < rank; r++)
            if (wi[r] != 0.0) ric_axpy(nt, -wi[r], X + (size_t)r * nt, xi);
        double d = wi[i];
        for (int t = 0; t < nt; t++) xi[t] /= d;
    }
    int *zp = st->zpos, *tp = ws->tpos;
    for (int i = 0; i < nx; i++) zp[i] = i, tp[i] = i;
    for (int j = 0; j < nu; j++) zp[nx + st->cperm[j]] = nx + j;
    for (int j = 0; j < rank; j++) tp[nx + j] = -1;
    for (int j = 0; j < nv; j++) tp[nx + rank + j] = nx + j;
}

/* The nonzeros of the stage Hessian H (nz x nz): those of the last call when every entry off
 * that list is zero (sum |H| over them, 0 unless one is nonzero or NaN: a product per entry
 * that vectorises, where finding them is a branch per entry), else found again; then their
 * values packed (hval), while H is in cache. */
static void ric_pattern(RicStage *s, const double *H) {
    int nz = s->nx + s->nu, n = nz * nz;
    int same = 0;
    if (s->nnz >= 0) {
        double off[4] = {0.0, 0.0, 0.0, 0.0};
        const unsigned char *m = s->hoff;
        int i = 0;
        for (; i + 4 <= n; i += 4)
            for (int j = 0; j < 4; j++) off[j] += fabs(H[i + j]) * (double)m[i + j];
        for (; i < n; i++) off[0] += fabs(H[i]) * (double)m[i];
        same = (off[0] + off[1]) + (off[2] + off[3]) == 0.0;
    }
    if (!same) {
        int count = 0;
        for (int j = 0; j < nz; j++) {
            s->hcol[j] = count;
            const double *hj = H + (size_t)j * nz;
            unsigned char *mj = s->hoff + (size_t)j * nz;
            for (int i = 0; i < nz; i++) {
                mj[i] = hj[i] != 0.0 ? 0 : 1;
                if (hj[i] != 0.0) s->hrow[count++] = i;
            }
        }
        s->hcol[nz] = count;
        s->nnz = count;
    }
    for (int j = 0; j < nz; j++) {
        const double *hj = H + (size_t)j * nz;
        for (int e = s->hcol[j]; e < s->hcol[j + 1]; e++) s->hval[e] = hj[s->hrow[e]];
    }
}

/* Y (row-major nz x nt, rows in position order) = Hb T + [0 | g], T = dz/dr; Hb = H + diag(dd)
 * (H dense nz x nz, its zeros skipped). */
static void ric_hessian_times_map(const RicStage *st, ric_ws *ws, const double *g, int nt) {
    int nx = st->nx, nz = nx + st->nu;
    const int *zp = st->zpos, *tp = ws->tpos;
    double *Y = ws->Y;
    const double *X = ws->X, *dd = ws->dd;
    memset(Y, 0, sizeof(double) * (size_t)nz * nt);
    for (int j = 0; j < nz; j++) {
        const double *hj = st->hval + st->hcol[j];
        int pj = zp[j], tj = tp[pj];
        const int *rows = st->hrow + st->hcol[j], nj = st->hcol[j + 1] - st->hcol[j];
        if (tj >= 0) {
            for (int e = 0; e < nj; e++) Y[(size_t)zp[rows[e]] * nt + tj] += hj[e];
            Y[(size_t)pj * nt + tj] += dd[j];
        } else {
            const double *xj = X + (size_t)(pj - nx) * nt;
            for (int e = 0; e < nj; e++) ric_axpy(nt, hj[e], xj, Y + (size_t)zp[rows[e]] * nt);
            ric_axpy(nt, dd[j], xj, Y + (size_t)pj * nt);
        }
        Y[(size_t)pj * nt + nt - 1] += g[j];
    }
}

/* Hr (row-major nt x nt) = T' Y, the stage cost in the reduced coordinates (its last column the
 * linear term). */
static void ric_reduce_stage_cost(const RicStage *st, ric_ws *ws, int nt) {
    int nx = st->nx, rank = st->rank, nz = nx + st->nu;
    double *Hr = ws->Hr;
    const double *X = ws->X, *Y = ws->Y;
    const int *tp = ws->tpos;
    memset(Hr, 0, sizeof(double) * (size_t)nt * nt);
    for (int q = 0; q < nz; q++)
        if (tp[q] >= 0) ric_axpy(nt, 1.0, Y + (size_t)q * nt, Hr + (size_t)tp[q] * nt);
    for (int l = 0; l < rank; l++) {
        const double *xl = X + (size_t)l * nt, *yl = Y + (size_t)(nx + l) * nt;
        for (int a = 0; a < nt - 1; a++)
            if (xl[a] != 0.0) ric_axpy(nt, xl[a], yl, Hr + (size_t)a * nt);
    }
}

/* Hr += (M T + [0 | b])' (P (M T + [0 | b]) + [0 | p]): the cost-to-go of x_{k+1} = M z + b. */
static void ric_reduce_cost_to_go(const RicStage *st, ric_ws *ws, const double *M, const double *b, int nxn,
                              const double *P, const double *p, int nt) {
    int nx = st->nx, nz = nx + st->nu;
    const int *zp = st->zpos, *tp = ws->tpos;
    double *MT = ws->MT, *PMT = ws->PMT, *Hr = ws->Hr;
    const double *X = ws->X;
    memset(MT, 0, sizeof(double) * (size_t)nxn * nt);
    for (int r = 0; r < nxn; r++) MT[(size_t)r * nt + nt - 1] = b[r];
    for (int j = 0; j < nz; j++) {
        const double *mj = M + (size_t)j * nxn;
        int pj = zp[j], tj = tp[pj];
        if (tj >= 0)
            for (int r = 0; r < nxn; r++) MT[(size_t)r * nt + tj] += mj[r];
        else
            for (int r = 0; r < nxn; r++)
                if (mj[r] != 0.0) ric_axpy(nt, mj[r], X + (size_t)(pj - nx) * nt, MT + (size_t)r * nt);
    }
    for (int r = 0; r < nxn; r++) {
        double *pr = PMT + (size_t)r * nt;
        memset(pr, 0, sizeof(double) * (size_t)nt);
        for (int s = 0; s < nxn; s++) ric_axpy(nt, RIC_AT(P, nxn, r, s), MT + (size_t)s * nt, pr);
        pr[nt - 1] += p[r];
    }
    for (int r = 0; r < nxn; r++) {
        const double *mr = MT + (size_t)r * nt, *pr = PMT + (size_t)r * nt;
        for (int a = 0; a < nt - 1; a++)
            if (mr[a] != 0.0) ric_axpy(nt, mr[a], pr, Hr + (size_t)a * nt);
    }
}

/* From Hr: u_N = V [x; 1] (row-major nu_N x (nx + 1); Cholesky of Hr's u_N block S), P, p
 * (the Schur complement) and the closed loop u = K [x; 1] in the original u order. 0, -1 when S
 * is not positive definite, RIC_NONFINITE on a NaN. */
static int ric_close_loop(RicStage *st, ric_ws *ws, int nt) {
    int nx = st->nx, nu = st->nu, rank = st->rank, nv = nu - rank, nc = nx + 1;
    const double *Hr = ws->Hr, *X = ws->X;
    double *S = ws->S, *V = ws->V, *row = ws->vec;
    const int *cp = st->cperm;
#define HR(a, t) Hr[(size_t)(a) * nt + (t)]
    for (int c = 0; c < nv; c++)
        for (int r = 0; r < nv; r++) RIC_AT(S, nv, r, c) = 0.5 * (HR(nx + r, nx + c) + HR(nx + c, nx + r));
    if (nv > 0) {
        int ok = ric_cholesky(nv, S);
        if (ok != 1) return ok < 0 ? RIC_NONFINITE : -1;
    }
    for (int r = 0; r < nv; r++) {
        double *vr = V + (size_t)r * nc;
        for (int c = 0; c < nx; c++) vr[c] = -HR(nx + r, c);
        vr[nx] = -HR(nx + r, nt - 1);
    }
    if (nv > 0) ric_chol_solve(nv, S, nc, V);
    for (int r = 0; r < nx; r++) memcpy(st->Hxu + (size_t)r * nv, Hr + (size_t)r * nt + nx, sizeof(double) * (size_t)nv);
    for (int r = 0; r < nx; r++) { /* [P | p] row r = Hr[r, x | 1] + Hr[r, u_N] V */
        for (int c = 0; c < nx; c++) row[c] = HR(r, c);
        row[nx] = HR(r, nt - 1);
        for (int l = 0; l < nv; l++) ric_axpy(nc, HR(r, nx + l), V + (size_t)l * nc, row);
        memcpy(st->P + (size_t)r * nx, row, sizeof(double) * (size_t)nx);
        st->p[r] = row[nx];
    }
#undef HR
    for (int c = 0; c < nx; c++)
        for (int r = c + 1; r < nx; r++) {
            double sum = 0.5 * (RIC_AT(st->P, nx, r, c) + RIC_AT(st->P, nx, c, r));
            RIC_AT(st->P, nx, r, c) = RIC_AT(st->P, nx, c, r) = sum;
        }
    for (int j = 0; j < nv; j++) memcpy(st->K + (size_t)cp[rank + j] * nc, V + (size_t)j * nc, sizeof(double) * (size_t)nc);
    for (int i = 0; i < rank; i++) { /* u_B = X [x; V [x; 1]; 1] */
        const double *xi = X + (size_t)i * nt;
        double *ki = st->K + (size_t)cp[i] * nc;
        for (int c = 0; c < nx; c++) ki[c] = xi[c];
        ki[nx] = xi[nt - 1];
        for (int j = 0; j < nv; j++) ric_axpy(nc, xi[nx + j], V + (size_t)j * nc, ki);
    }
    return 0;
}

/* MT (n x nt, row-major) = T itself, for x_0's virtual stage (z = x_0, no dynamics): its carried
 * rows are those of stage 0 on x_0 directly. */
static void ric_identity_map(const RicStage *st, ric_ws *ws, int nt) {
    int nz = st->nx + st->nu;
    const int *zp = st->zpos, *tp = ws->tpos;
    double *MT = ws->MT;
    memset(MT, 0, sizeof(double) * (size_t)nz * nt);
    for (int j = 0; j < nz; j++) {
        int pj = zp[j], tj = tp[pj];
        if (tj >= 0)
            MT[(size_t)j * nt + tj] = 1.0;
        else
            memcpy(MT + (size_t)j * nt, ws->X + (size_t)(pj - st->nx) * nt, sizeof(double) * (size_t)nt);
    }
}

/* Carried rows are solved (folded) at the first stage where their Psi, scaled to a unit
 * diagonal, has no pivot below RIC_FOLD_RTOL (each row keeps that share of its reach by the
 * controls when the others are held), and at x_0's virtual stage in any case, where a pivot
 * below RIC_PSI_RTOL marks a row dependent on the others (multiplier 0, as for the rows x_0
 * sets aside). */
#define RIC_FOLD_RTOL 3e-4
#define RIC_FOLD_STIFF 1e4
#define RIC_PSI_RTOL 1e-13

/* Psi (the stage's nc x nc block of ws->Psi, lower triangle) into st->Pf: a Cholesky with
 * diagonal pivoting on Psi scaled to a unit diagonal (its pivots are then scale-free: the share
 * of a row's reach by the controls that the other rows leave it), stopped at the first pivot
 * below rtol. Returns the rank. */
static int ric_factor_psi(RicStage *st, const ric_ws *ws, double rtol) {
    int n = st->nc, lp = ws->pcap;
    double *A = st->Pf, *d = ws->nuv; /* d: Psi's diagonal (scratch until the forward pass) */
    int *pp = st->fperm;
    for (int i = 0; i < n; i++) {
        pp[i] = i;
        for (int j = 0; j <= i; j++) RIC_AT(A, n, i, j) = RIC_AT(A, n, j, i) = ws->Psi[(size_t)i * lp + j];
        d[i] = RIC_AT(A, n, i, i);
    }
    int r = 0;
    for (; r < n; r++) {
        int q = r;
        double best = -1.0;
        for (int i = r; i < n; i++) {
            double v = d[pp[i]] > 0.0 ? RIC_AT(A, n, i, i) / d[pp[i]] : 0.0;
            if (v > best) best = v, q = i;
        }
        if (!(best >= rtol)) break;
        if (q != r) { /* symmetric swap of r and q */
            for (int c = 0; c < n; c++) {
                double t = RIC_AT(A, n, r, c);
                RIC_AT(A, n, r, c) = RIC_AT(A, n, q, c), RIC_AT(A, n, q, c) = t;
            }
            for (int c = 0; c < n; c++) {
                double t = RIC_AT(A, n, c, r);
                RIC_AT(A, n, c, r) = RIC_AT(A, n, c, q), RIC_AT(A, n, c, q) = t;
            }
            int t = pp[r];
            pp[r] = pp[q], pp[q] = t;
        }
        double piv = sqrt(RIC_AT(A, n, r, r));
        RIC_AT(A, n, r, r) = piv;
        for (int i = r + 1; i < n; i++) RIC_AT(A, n, i, r) /= piv;
        for (int j = r + 1; j < n; j++)
            for (int i = j; i < n; i++) {
                RIC_AT(A, n, i, j) -= RIC_AT(A, n, i, r) * RIC_AT(A, n, j, r);
                RIC_AT(A, n, j, i) = RIC_AT(A, n, i, j);
            }
    }
    return r;
}

/* y <- Psi^+ y with st's factor (rank frank; the rows beyond it get 0): y in the rows' order,
 * tmp scratch (nc). */
static void ric_psi_solve(const RicStage *st, double *y, double *tmp) {
    int n = st->nc, r = st->frank;
    const double *A = st->Pf;
    const int *pp = st->fperm;
    for (int i = 0; i < r; i++) {
        double s = y[pp[i]];
        for (int l = 0; l < i; l++) s -= RIC_AT(A, n, i, l) * tmp[l];
        tmp[i] = s / RIC_AT(A, n, i, i);
    }
    for (int i = r - 1; i >= 0; i--) {
        double s = tmp[i];
        for (int l = i + 1; l < r; l++) s -= RIC_AT(A, n, l, i) * tmp[l];
        tmp[i] = s / RIC_AT(A, n, i, i);
    }
    for (int i = 0; i < n; i++) y[pp[i]] = i < r ? tmp[i] : 0.0;
}

/* The carried rows' multipliers where they are solved: nu = Psi^+ (F x + f) (the maximum of
 * V_k(x, nu) over nu), into ws->nuv. */
static void ric_fold_multipliers(const RicStage *st, ric_ws *ws, const double *x) {
    double *nu = ws->nuv;
    for (int i = 0; i < st->nc; i++) nu[i] = st->f[i] + ric_dot(st->nx, st->F + (size_t)i * st->nx, x);
    ric_psi_solve(st, nu, ws->Fc);
}

/* p += F' Psi^-1 f (the folded cost-to-go's linear term; P's quadratic one is ric_fold's). */
static void ric_fold_linear(RicStage *st, ric_ws *ws) {
    double *y = ws->Z;
    memcpy(y, st->f, sizeof(double) * (size_t)st->nc);
    ric_psi_solve(st, y, ws->Fc);
    for (int i = 0; i < st->nc; i++) ric_axpy(st->nx, y[i], st->F + (size_t)i * st->nx, st->p);
}

/* The carried rows solved at this stage: V_k(x) = max over nu of V_k(x, nu) = 1/2 x'(P + F'
 * Psi^-1 F) x + (p + F' Psi^-1 f)' x + const, an exact cost-to-go without them (Psi positive
 * definite adds their nc negative eigenvalues to the inertia). The stages before start afresh. */
static void ric_fold(RicStage *st, ric_ws *ws) {
    int nx = st->nx, nc = st->nc;
    const double *Y = ws->Z;
    st->fold = 1, st->nco = 0;
    for (int c = 0; c < nx; c++)
        for (int r = 0; r <= c; r++) {
            double sum = 0.0;
            for (int i = 0; i < nc; i++) sum += st->F[(size_t)i * nx + r] * Y[(size_t)i * nx + c];
            RIC_AT(st->P, nx, r, c) += sum;
            if (r != c) RIC_AT(st->P, nx, c, r) += sum;
        }
    if (nx > 0) ric_fold_linear(st, ws);
}

/* Y = Psi^-1 F (row-major nc x nx, into ws->Z) with st's factor of that rank. */
static void ric_fold_gain(RicStage *st, ric_ws *ws, int rank) {
    int nx = st->nx, nc = st->nc;
    double *Y = ws->Z, *col = ws->Fc, *tmp = ws->Fc + nc;
    st->frank = rank;
    for (int c = 0; c < nx; c++) {
        for (int i = 0; i < nc; i++) col[i] = st->F[(size_t)i * nx + c];
        ric_psi_solve(st, col, tmp);
        for (int i = 0; i < nc; i++) Y[(size_t)i * nx + c] = col[i];
    }
}

/* How much stiffer a fold would make the cost-to-go: the largest diagonal entry of F' Psi^-1 F
 * (ric_fold_gain's Y) over P's largest (infinite when P has none > 0). A row barely reached by
 * the controls so far (the end state through one short segment) folded at once would add
 * curvature ~1 / reach to P, and every stage before would solve with a reduced Hessian that
 * ill-conditioned. (Against P's largest, not each state's own: a state the cost-to-go does not
 * curve, such as one only the rows fix, has P_jj = 0.) */
static double ric_fold_stiffness(const RicStage *st, const ric_ws *ws) {
    int nx = st->nx, nc = st->nc;
    double add = 0.0, top = 0.0;
    for (int j = 0; j < nx; j++) {
        double a = 0.0, pj = RIC_AT(st->P, nx, j, j);
        for (int i = 0; i < nc; i++) a += st->F[(size_t)i * nx + j] * ws->Z[(size_t)i * nx + j];
        add = a > add ? a : add;
        top = pj > top ? pj : top;
    }
    return top > 0.0 ? add / top : INFINITY;
}

/* The carried rows of V_k(x, nu) = 1/2 x'P x + p'x + nu'(F x + f) - 1/2 nu' Psi nu (the rows with
 * multipliers nu, which the stages before k do not eliminate): those of the next stage n1 through
 * the dynamics (F_{k+1} (M T r + b) + f_{k+1}, with ws->MT = M T + [0 | b]; x_0's virtual stage:
 * MT = T), then this stage's own (W's last nn rows, their pivot columns eliminated: in r
 * directly). With Fc (nc x nt) their value in r = [x; u_N; 1], u_N's minimiser moves by
 * -S^-1 FcN' nu, so F = Fc_x + FcN V_x, f = Fc_1 + FcN V_1, Psi += FcN S^-1 FcN' (kept in
 * ws->Psi, multipliers in the order the backward pass meets their rows) and u = K [x; 1] + L nu.
 * They are solved here when Psi allows (ric_fold), and at x_0's virtual stage (last) in any case.
 * 1, 0 when out of memory. */
static int ric_carry(RicStage *st, ric_ws *ws, const RicStage *n1, int nt, int last, double rtol, double atol) {
    int nx = st->nx, nu = st->nu, rank = st->rank, nv = nu - rank, nz = nx + nu, ld = nz + 1, nc1 = nx + 1;
    int ncn = n1 ? n1->nco : 0, nn = st->nn, nc = ncn + nn, nxn = n1 ? n1->nx : 0;
    st->nc = st->nco = nc, st->fold = 0;
    if (nc == 0) return 1;
    if (!ric_stage_reserve_carried(st, nc) || !ric_ws_reserve_carried(ws, nc, ncn)) return 0;
    double *Fc = ws->Fc, *Z = ws->Z, *Psi = ws->Psi, *FcN = st->FcN;
    const double *MT = ws->MT, *V = ws->V, *X = ws->X;
    int lp = ws->pcap;
    for (int i = 0; i < ncn; i++) { /* F_{k+1} MT + [0 | f_{k+1}] */
        double *fi = Fc + (size_t)i * nt;
        memset(fi, 0, sizeof(double) * (size_t)nt);
        for (int r = 0; r < nxn; r++) ric_axpy(nt, n1->F[(size_t)i * nxn + r], MT + (size_t)r * nt, fi);
        fi[nt - 1] += n1->f[i];
    }
    for (int i = 0; i < nn; i++) { /* the stage's own: [x part | u_N part | constant] */
        const double *wi = st->W + (size_t)(rank + st->nr + i) * ld;
        double *fi = Fc + (size_t)(ncn + i) * nt;
        for (int t = 0; t < nx; t++) fi[t] = wi[nu + t];
        for (int t = 0; t < nv; t++) fi[nx + t] = wi[rank + t];
        fi[nt - 1] = wi[nz];
    }
    for (int i = 0; i < nc; i++) { /* the elimination's rank test, row by row: a u_N part below
                                      rtol times the row's largest entry is rounding (a row that
                                      the rows eliminated or passed back have made dependent) */
        double *fi = Fc + (size_t)i * nt, *ni = FcN + (size_t)i * nv, top = 0.0, u = 0.0;
        for (int t = 0; t < nx + nv; t++) top = fabs(fi[t]) > top ? fabs(fi[t]) : top;
        for (int t = 0; t < nv; t++) u = fabs(fi[nx + t]) > u ? fabs(fi[nx + t]) : u;
        if (u <= rtol * top || u <= atol)
            for (int t = 0; t < nv; t++) fi[nx + t] = 0.0;
        memcpy(ni, fi + nx, sizeof(double) * (size_t)nv);
    }
    for (int l = 0; l < nv; l++)
        for (int i = 0; i < nc; i++) Z[(size_t)l * nc + i] = FcN[(size_t)i * nv + l];
    if (nv > 0) ric_chol_solve(nv, st->S, nc, Z); /* Z = S^-1 FcN' */
    for (int i = 0; i < nc; i++) { /* F, f */
        const double *fi = Fc + (size_t)i * nt, *ni = FcN + (size_t)i * nv;
        double *Fi = st->F + (size_t)i * nx, row1 = fi[nt - 1];
        memcpy(Fi, fi, sizeof(double) * (size_t)nx);
        for (int l = 0; l < nv; l++) {
            ric_axpy(nx, ni[l], V + (size_t)l * nc1, Fi);
            row1 += ni[l] * V[(size_t)l * nc1 + nx];
        }
        st->f[i] = row1;
    }
    for (int i = ncn; i < nc; i++) memset(Psi + (size_t)i * lp, 0, sizeof(double) * (size_t)(i + 1));
    for (int i = 0; i < nc; i++) { /* Psi's lower triangle += FcN Z */
        const double *ni = FcN + (size_t)i * nv;
        double *pi = Psi + (size_t)i * lp;
        for (int l = 0; l < nv; l++) ric_axpy(i + 1, ni[l], Z + (size_t)l * nc, pi);
    }
    for (int j = 0; j < nv; j++) { /* L: u_N's -Z, u_B's X_uN (-Z) */
        double *lj = st->L + (size_t)st->cperm[rank + j] * nc;
        for (int i = 0; i < nc; i++) lj[i] = -Z[(size_t)j * nc + i];
    }
    for (int b = 0; b < rank; b++) {
        double *lb = st->L + (size_t)st->cperm[b] * nc;
        memset(lb, 0, sizeof(double) * (size_t)nc);
        for (int j = 0; j < nv; j++) ric_axpy(nc, -X[(size_t)b * nt + nx + j], Z + (size_t)j * nc, lb);
    }
    int rank_psi = ric_factor_psi(st, ws, last ? RIC_PSI_RTOL : RIC_FOLD_RTOL);
    if (last || rank_psi == nc) {
        ric_fold_gain(st, ws, rank_psi);
        if (last || ric_fold_stiffness(st, ws) <= RIC_FOLD_STIFF) ric_fold(st, ws);
    }
    return 1;
}

/* The backward step of one stage whose rows W are stacked (st->m): H (nz x nz), g, ws->dd the
 * diagonal added to H; M (nxn x nz), b, P, p the dynamics and the next cost-to-go (nxn = 0: none),
 * n1 the next stage (its carried rows; NULL: none), x0: x_0's virtual stage. Out: u = K [x; 1] + L nu, P, p, G, h, F, f;
 * 0, -1 when the reduced Hessian is not positive definite, RIC_NONFINITE on a NaN, RIC_NO_MEMORY. */
static int ric_stage_backward(RicStage *st, ric_ws *ws, const double *g, const double *M,
                          const double *b, int nxn, const double *P, const double *p, const RicStage *n1,
                          int x0, double rtol, double atol) {
    int nx = st->nx, nu = st->nu, nz = nx + nu;
    int status = ric_eliminate(st, rtol, atol);
    if (status != 0) return status;
    int rank = st->rank, nt = nx + (nu - rank) + 1;
    ws->X = st->X, ws->MT = st->MT, ws->S = st->S;
    for (int i = rank; i < rank + st->nr; i++) {
        const double *wi = st->W + (size_t)i * (nz + 1);
        for (int c = 0; c < nx; c++) RIC_AT(st->G, st->nr, i - rank, c) = wi[nu + c];
        st->h[i - rank] = wi[nz];
    }
    ric_reduced_map(st, ws, nt);
    ric_hessian_times_map(st, ws, g, nt);
    ric_reduce_stage_cost(st, ws, nt);
    if (nxn > 0) ric_reduce_cost_to_go(st, ws, M, b, nxn, P, p, nt);
    status = ric_close_loop(st, ws, nt);
    if (status != 0) return status;
    if (x0 && n1->nco > 0) ric_identity_map(st, ws, nt); /* x_0's: z is x_0 itself */
    return ric_carry(st, ws, n1, nt, x0, rtol, atol) ? 0 : RIC_NO_MEMORY; /* x_0's: rows end there */
}

/* Multipliers of a stage's stacked rows (m, stack order) from u's stationarity on the basic
 * controls and those of its rows left after the elimination (nu_back, m - rank: passed back,
 * then carried): y = P' L^-T [eta; nu_back] with U11' eta = -r_uB, r_u = g_u + (Hb z)_u + B' w
 * + add (w = P_{k+1} x_{k+1} + p_{k+1} + F_{k+1}' nu; NULL: none; add: NULL, or x_0's F_0' nu). */
static void ric_stage_multipliers(const RicStage *st, ric_ws *ws, const double *g, const double *z,
                              const double *M, const double *w, int nxn, const double *add, const double *nu_back,
                              double *y) {
    int nx = st->nx, nu = st->nu, m = st->m, rank = st->rank, nz = nx + nu, ld = nz + 1;
    const double *W = st->W, *dd = ws->dd;
    double *t = ws->ybuf, *ru = ws->vec;
    for (int r = 0; r < nu; r++) ru[r] = g[nx + r] + dd[nx + r] * z[nx + r];
    for (int l = 0; l < nz; l++) { /* (H z)_u */
        for (int e = st->hcol[l]; e < st->hcol[l + 1]; e++)
            if (st->hrow[e] >= nx) ru[st->hrow[e] - nx] += st->hval[e] * z[l];
    }
    for (int r = 0; r < nu && w; r++) {
        ru[r] += ric_dot(nxn, M + (size_t)(nx + r) * nxn, w);
    }
    for (int r = 0; r < nu && add; r++) ru[r] += add[r];
    /* Row-oriented substitutions (W's rows are contiguous): U11' eta = -r_uB, then
     * eta - L21' nu_back, then L11'^-1. */
    for (int i = 0; i < rank; i++) t[i] = -ru[st->cperm[i]];
    for (int l = 0; l < rank; l++) {
        const double *wl = W + (size_t)l * ld;
        t[l] /= wl[l];
        ric_axpy(rank - l - 1, -t[l], wl + l + 1, t + l + 1);
    }
    for (int l = rank; l < m; l++) ric_axpy(rank, -nu_back[l - rank], W + (size_t)l * ld, t);
    for (int l = rank - 1; l > 0; l--) ric_axpy(l, -t[l], W + (size_t)l * ld, t);
    for (int i = rank; i < m; i++) t[i] = nu_back[i - rank];
    for (int i = 0; i < m; i++) y[st->perm[i]] = t[i];
}

/* ws->dd = stage k's diag + delta (the passes after the backward one read the Hessian's kept
 * values, hval, and need only this). */
static void ric_stage_diag(ric_ws *ws, int k, const double *diag, double delta) {
    int nz = ws->nx[k] + ws->nu[k];
    for (int i = 0; i < nz; i++) ws->dd[i] = diag[ws->og[k] + i] + delta;
}

/* Stage k's Hessian with the barrier's inequality rows (Hb less its diagonal; H itself when
 * there are none) and ws->dd = diag + delta. */
static const double *ric_stage_hessian(ric_ws *ws, int k, const double *H, const double *GI, const double *sig,
                                   const double *diag, double delta) {
    int nz = ws->nx[k] + ws->nu[k], ni = ws->ni[k];
    ric_stage_diag(ws, k, diag, delta);
    const double *Hk = H + ws->oH[k];
    if (ni == 0) return Hk;
    double *Hb = ws->Hb;
    memcpy(Hb, Hk, sizeof(double) * (size_t)nz * nz);
    const double *Gk = GI + ws->oGI[k];
    for (int r = 0; r < ni; r++) { /* G' diag(sig) G */
        double wr = sig[ws->osig[k] + r];
        for (int c = 0; c < nz; c++) {
            double gc = wr * RIC_AT(Gk, ni, r, c);
            if (gc == 0.0) continue;
            for (int i = 0; i < nz; i++) RIC_AT(Hb, nz, i, c) += gc * RIC_AT(Gk, ni, r, i);
        }
    }
    return Hb;
}

/* Stage k's rows (row-major, [D | C | e]): its own, then those passed back by k + 1 pulled
 * through the dynamics, [G B | G A | G b + h]. 0, or -1 when out of memory. */
static int ric_stack_rows(ric_ws *ws, int k, const double *AB, const double *b, const double *CD, const double *e) {
    RicStage *s = &ws->st[k + 1];
    int N = ws->N, ne = ws->ne[k], nx = ws->nx[k], nu = ws->nu[k], nz = nx + nu, ld = nz + 1;
    int nxn = k < N ? ws->nx[k + 1] : 0;
    const RicStage *n1 = k < N ? &ws->st[k + 2] : NULL;
    s->m = ne + (n1 ? n1->nr : 0);
    if (!ric_stage_reserve(s, s->m)) return -1;
    double *W = s->W;
    const double *CDk = CD + ws->oCD[k], *ek = e + ws->oe[k];
    for (int c = 0; c < nz; c++) {
        const double *col = CDk + (size_t)c * ne;
        int to = c < nx ? nu + c : c - nx;
        for (int i = 0; i < ne; i++) W[(size_t)i * ld + to] = col[i];
    }
    for (int i = 0; i < ne; i++) W[(size_t)i * ld + nz] = ek[i];
    if (n1 && n1->nr > 0) {
        const double *ABk = AB + ws->oAB[k], *bk = b + ws->ob[k];
        for (int i = 0; i < n1->nr; i++) {
            double *wi = W + (size_t)(ne + i) * ld;
            for (int c = 0; c <= nz; c++) {
                const double *ac = c < nz ? ABk + (size_t)c * nxn : bk;
                double sum = c < nz ? 0.0 : n1->h[i];
                for (int l = 0; l < nxn; l++) sum += RIC_AT(n1->G, n1->nr, i, l) * ac[l];
                wi[c < nx ? nu + c : (c < nz ? c - nx : nz)] = sum;
            }
        }
    }
    return 0;
}

static int ric_all_finite(size_t n, const double *v) {
    double acc = 0.0;
    for (size_t i = 0; i < n; i++) acc += v[i] * 0.0; /* NaN for a NaN or an infinity */
    return acc == 0.0;
}

/* A stage's reduced Hessian failed with rows carried in from n1: without them it lacks their
 * curvature (the dual cost-to-go of a longer carry can be indefinite where the problem is not),
 * so they are solved at n1 if their Psi has full rank (1: the stage is to be done again), else
 * the failure stands (0). ws->Psi still holds n1's: the failed stage never reached ric_carry. */
static int ric_force_fold(RicStage *n1, ric_ws *ws) {
    if (!n1 || n1->nco == 0) return 0;
    int rank = ric_factor_psi(n1, ws, RIC_PSI_RTOL);
    if (rank < n1->nc) return 0;
    ric_fold_gain(n1, ws, rank);
    ric_fold(n1, ws);
    return 1;
}

/* Backward over the stages and the virtual stage of x_0. */
static int ric_backward(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                    const double *CD, const double *e, const double *GI, const double *sig, const double *diag,
                    double delta, double rtol, double atol) {
    int N = ws->N;
    for (int k = N; k >= 0; k--) {
        RicStage *s = &ws->st[k + 1], *n1 = k < N ? &ws->st[k + 2] : NULL;
        const double *Hk = ric_stage_hessian(ws, k, H, GI, sig, diag, delta);
        int nxn = k < N ? ws->nx[k + 1] : 0, status;
        do { /* again after a fold forced at k + 1 */
            if (ric_stack_rows(ws, k, AB, b, CD, e) != 0) return -1;
            ric_pattern(s, Hk);
            status = ric_stage_backward(s, ws, g + ws->og[k], AB + ws->oAB[k], b + ws->ob[k], nxn,
                                        n1 ? n1->P : NULL, n1 ? n1->p : NULL, n1, 0, rtol, atol);
        } while (status == -1 && ric_force_fold(n1, ws));
        if (status == -1) return k + 1;
        if (status == RIC_NO_MEMORY) return -1;
        if (status != 0) return status;
    }
    /* x_0: a stage with no state, H = P_0, g = p_0, rows = those passed back by stage 0. */
    RicStage *v = &ws->st[0], *s0 = &ws->st[1];
    int n0 = ws->nx[0], status;
    v->m = s0->nr;
    if (!ric_stage_reserve(v, v->m)) return -1;
    do {
        for (int i = 0; i < v->m; i++) {
            double *wi = v->W + (size_t)i * (n0 + 1);
            for (int c = 0; c < n0; c++) wi[c] = RIC_AT(s0->G, s0->nr, i, c);
            wi[n0] = s0->h[i];
        }
        memset(ws->dd, 0, sizeof(double) * (size_t)n0);
        ric_pattern(v, s0->P);
        status = ric_stage_backward(v, ws, s0->p, NULL, NULL, 0, NULL, NULL, s0, 1, rtol, atol);
    } while (status == -1 && ric_force_fold(s0, ws));
    if (status == -1) return N + 2;
    if (status == RIC_NO_MEMORY) return -1;
    if (status != 0) return status;
    int mmax = 0; /* room for the forward pass's multiplier vectors */
    for (int k = 0; k <= N + 1; k++) mmax = ws->st[k].m > mmax ? ws->st[k].m : mmax;
    if (mmax + 1 > ws->ystride) {
        double *y = realloc(ws->ybuf, sizeof(double) * 4 * ((size_t)mmax + 1));
        if (!y) return -1;
        ws->ybuf = y, ws->ystride = mmax + 1;
    }
    return 0;
}

/* The multipliers of a stage's rows left after its elimination, in W's order: those without u
 * (passed back: back, from the stage before; NULL: x_0's, dependent, 0) and its carried rows
 * (nu after those of the later stages n1). */
static void ric_tail_multipliers(const RicStage *st, const RicStage *n1, const double *back, const double *nu,
                                 double *tail) {
    if (back)
        memcpy(tail, back, sizeof(double) * (size_t)st->nr);
    else
        memset(tail, 0, sizeof(double) * (size_t)st->nr);
    if (st->nn > 0) memcpy(tail + st->nr, nu + (n1 ? n1->nco : 0), sizeof(double) * (size_t)st->nn);
}

/* Forward: the carried rows' multipliers nu, x_0, u_k = K_k [x_k; 1] + L_k nu and the dynamics;
 * the multipliers stage by stage. */
static void ric_forward(ric_ws *ws, const double *g, const double *AB, const double *b, const double *diag,
                        double delta, double *z, double *pi, double *mu) {
    int N = ws->N;
    RicStage *v = &ws->st[0], *s0 = &ws->st[1];
    double *yv = ws->ybuf + ws->ystride, *ystack = yv + ws->ystride, *tail = ystack + ws->ystride;
    double *wv = ws->Hr, *add = ws->PMT;
    const double *nu = ws->nuv;
    int n0 = ws->nx[0];
    if (v->fold) ric_fold_multipliers(v, ws, NULL);
    for (int r = 0; r < n0; r++) z[r] = v->K[r] + (v->nc > 0 ? ric_dot(v->nc, v->L + (size_t)r * v->nc, nu) : 0.0);
    memset(ws->dd, 0, sizeof(double) * (size_t)n0);
    memset(add, 0, sizeof(double) * (size_t)n0); /* F_0' nu: stage 0's carried rows on x_0 */
    for (int i = 0; i < s0->nco; i++) ric_axpy(n0, nu[i], s0->F + (size_t)i * n0, add);
    ric_tail_multipliers(v, s0, NULL, nu, tail);
    ric_stage_multipliers(v, ws, s0->p, z, NULL, NULL, 0, add, tail, yv); /* x_0's rows */
    size_t oz = 0, opi = 0, omu = 0;
    for (int k = 0; k <= N; k++) {
        RicStage *s = &ws->st[k + 1];
        const RicStage *n1 = k < N ? &ws->st[k + 2] : NULL;
        int nx = ws->nx[k], nu_k = ws->nu[k], nz = nx + nu_k, nxn = k < N ? ws->nx[k + 1] : 0;
        double *xk = z + oz, *uk = z + oz + nx;
        if (s->fold) ric_fold_multipliers(s, ws, xk);
        for (int r = 0; r < nu_k; r++) {
            const double *kr = s->K + (size_t)r * (nx + 1);
            uk[r] = kr[nx] + ric_dot(nx, kr, xk);
            if (s->nc > 0) uk[r] += ric_dot(s->nc, s->L + (size_t)r * s->nc, nu);
        }
        const double *ABk = AB + ws->oAB[k], *w = NULL;
        if (n1) { /* x_{k+1} = A x + B u + b, w = P x_{k+1} + p + F' nu */
            double *xn = z + oz + nz;
            memcpy(xn, b + ws->ob[k], sizeof(double) * (size_t)nxn);
            for (int l = 0; l < nz; l++) ric_axpy(nxn, z[oz + l], ABk + (size_t)l * nxn, xn);
            memcpy(wv, n1->p, sizeof(double) * (size_t)nxn);
            for (int l = 0; l < nxn; l++) ric_axpy(nxn, xn[l], n1->P + (size_t)l * nxn, wv);
            for (int i = 0; i < n1->nco; i++) ric_axpy(nxn, nu[i], n1->F + (size_t)i * nxn, wv);
            w = wv;
        }
        ric_stage_diag(ws, k, diag, delta);
        ric_tail_multipliers(s, n1, yv, nu, tail);
        ric_stage_multipliers(s, ws, g + ws->og[k], z + oz, ABk, w, nxn, NULL, tail, ystack);
        memcpy(mu + omu, ystack, sizeof(double) * (size_t)ws->ne[k]);
        omu += (size_t)ws->ne[k];
        if (k < N) { /* pi_k = -(P x_{k+1} + p + G' nu_{k+1}) */
            const double *nun = ystack + ws->ne[k];
            for (int r = 0; r < nxn; r++) {
                double sum = wv[r];
                for (int l = 0; l < n1->nr; l++) sum += RIC_AT(n1->G, n1->nr, l, r) * nun[l];
                pi[opi + r] = -sum;
            }
            memcpy(yv, nun, sizeof(double) * (size_t)n1->nr);
            opi += (size_t)nxn;
        }
        oz += (size_t)nz;
    }
}

/* The backward step of one stage for another right-hand side (g, the stacked rows' constants
 * v (m, stack order), b, the next p and f) with the matrices of the last full backward step: the
 * rows' elimination, X, M T, S, Hr[x, u_N] and FcN as kept. Out: K's last column, p, h, f. */
static void ric_stage_backward_rhs(RicStage *st, ric_ws *ws, const double *g, double *v,
                               const double *M, const double *b, int nxn, const double *P, const double *p,
                               const RicStage *n1, int x0) {
    int nx = st->nx, nu = st->nu, m = st->m, rank = st->rank, nv = nu - rank, nz = nx + nu, ld = nz + 1;
    int nt = nx + nv + 1, nc = nx + 1;
    const double *W = st->W, *X = st->X, *MT = st->MT, *S = st->S, *dd = ws->dd;
    const int *zp = st->zpos;
    double *t = ws->ybuf, *xa = ws->vec, *y = ws->Y, *hr = ws->Hr, *mt = ws->PMT, *pm = mt + nxn;
    double *vl = ws->V;
    for (int i = 0; i < m; i++) t[i] = v[st->perm[i]];
    for (int j = 0; j < rank; j++) /* L^-1, as the elimination applied it */
        for (int i = j + 1; i < m; i++) {
            double l = W[(size_t)i * ld + j];
            if (l != 0.0) t[i] += -l * t[j];
        }
    for (int i = rank; i < rank + st->nr; i++) st->h[i - rank] = t[i];
    for (int i = rank - 1; i >= 0; i--) { /* u_B's constant: -U11^-1 t */
        const double *wi = W + (size_t)i * ld;
        double sum = -t[i];
        for (int r = i + 1; r < rank; r++) sum += -wi[r] * xa[r];
        xa[i] = sum / wi[i];
    }
    for (int q = 0; q < nz; q++) y[q] = 0.0; /* Hb T's last column + g, position order */
    for (int j = 0; j < nz; j++) {
        int pj = zp[j];
        y[pj] += g[j];
        if (pj < nx || pj >= nx + rank) continue;
        double f = xa[pj - nx];
        for (int e = st->hcol[j]; e < st->hcol[j + 1]; e++) y[zp[st->hrow[e]]] += st->hval[e] * f;
        y[pj] += dd[j] * f;
    }
    for (int a = 0; a < nt - 1; a++) hr[a] = y[a < nx ? a : a + rank]; /* T' y */
    for (int l = 0; l < rank; l++) ric_axpy(nt - 1, y[nx + l], X + (size_t)l * nt, hr);
    if (nxn > 0) { /* + (M T)' (P (M T_last + b) + p) */
        for (int r = 0; r < nxn; r++) mt[r] = b[r];
        for (int j = 0; j < nz; j++) {
            int pj = zp[j];
            if (pj < nx || pj >= nx + rank) continue;
            ric_axpy(nxn, xa[pj - nx], M + (size_t)j * nxn, mt);
        }
        for (int r = 0; r < nxn; r++) {
            double sum = p[r];
            sum += ric_dot(nxn, P + (size_t)r * nxn, mt); /* P symmetric */
            pm[r] = sum;
        }
        for (int r = 0; r < nxn; r++) ric_axpy(nt - 1, pm[r], MT + (size_t)r * nt, hr);
    }
    for (int r = 0; r < nv; r++) vl[r] = -hr[nx + r];
    if (nv > 0) ric_chol_solve(nv, S, 1, vl);
    for (int r = 0; r < nx; r++) {
        double sum = hr[r];
        for (int l = 0; l < nv; l++) sum += st->Hxu[(size_t)r * nv + l] * vl[l];
        st->p[r] = sum;
    }
    for (int j = 0; j < nv; j++) st->K[(size_t)st->cperm[rank + j] * nc + nx] = vl[j];
    for (int i = 0; i < rank; i++) {
        const double *xi = X + (size_t)i * nt;
        double sum = xa[i];
        for (int j = 0; j < nv; j++) sum += xi[nx + j] * vl[j];
        st->K[(size_t)st->cperm[i] * nc + nx] = sum;
    }
    if (st->nc > 0) { /* f = Fc_1 + FcN V_1 (as ric_carry) */
        int ncn = n1 ? n1->nco : 0, nxr = n1 ? n1->nx : 0;
        if (x0) /* x_0's virtual stage: the next state's constant is T's, z itself */
            for (int j = 0; j < nz; j++) {
                int pj = zp[j];
                mt[j] = pj >= nx && pj < nx + rank ? xa[pj - nx] : 0.0;
            }
        for (int i = 0; i < ncn; i++) st->f[i] = n1->f[i] + ric_dot(nxr, n1->F + (size_t)i * nxr, mt);
        for (int i = 0; i < st->nn; i++) st->f[ncn + i] = t[rank + st->nr + i];
        for (int i = 0; i < st->nc; i++) st->f[i] += ric_dot(nv, st->FcN + (size_t)i * nv, vl);
        if (st->fold && nx > 0) ric_fold_linear(st, ws);
    }
}

/* The backward pass for another right-hand side (g, b, e) after a full one. */
static void ric_backward_rhs(ric_ws *ws, const double *g, const double *AB, const double *b, const double *e,
                             const double *diag, double delta) {
    int N = ws->N;
    double *v = ws->ybuf + 2 * (size_t)ws->ystride;
    for (int k = N; k >= 0; k--) {
        RicStage *s = &ws->st[k + 1];
        int ne = ws->ne[k], nxn = k < N ? ws->nx[k + 1] : 0;
        const RicStage *n1 = k < N ? &ws->st[k + 2] : NULL;
        const double *bk = b + ws->ob[k];
        memcpy(v, e + ws->oe[k], sizeof(double) * (size_t)ne);
        for (int i = 0; n1 && i < n1->nr; i++) {
            double sum = n1->h[i];
            for (int l = 0; l < nxn; l++) sum += RIC_AT(n1->G, n1->nr, i, l) * bk[l];
            v[ne + i] = sum;
        }
        ric_stage_diag(ws, k, diag, delta);
        ric_stage_backward_rhs(s, ws, g + ws->og[k], v, AB + ws->oAB[k], bk, nxn, n1 ? n1->P : NULL,
                               n1 ? n1->p : NULL, n1, 0);
    }
    RicStage *v0 = &ws->st[0], *s0 = &ws->st[1];
    memcpy(v, s0->h, sizeof(double) * (size_t)v0->m);
    memset(ws->dd, 0, sizeof(double) * (size_t)ws->nx[0]);
    ric_stage_backward_rhs(v0, ws, s0->p, v, NULL, NULL, 0, NULL, NULL, s0, 1);
}

/* The KKT residual of (z, pi, mu): rz = Hb z + g - M' pi_k + [pi_{k-1}; 0] + CD' mu (stationarity),
 * rpi = x_{k+1} - M z - b, rmu = CD z + e (rows), in res; returns its largest magnitude. */
static double ric_residual(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                       const double *CD, const double *e, const double *GI, const double *sig, const double *diag,
                       double delta, const double *z, const double *pi, const double *mu) {
    int N = ws->N;
    size_t nzt = ws->og[N + 1], npi = ws->ob[N + 1];
    double *rz = ws->res, *rpi = rz + nzt, *rmu = rpi + npi, worst = 0.0;
    for (int k = 0; k <= N; k++) {
        int nx = ws->nx[k], nz = nx + ws->nu[k], ne = ws->ne[k], ni = ws->ni[k], nxn = k < N ? ws->nx[k + 1] : 0;
        const double *zk = z + ws->og[k], *Hk = H + ws->oH[k], *CDk = CD + ws->oCD[k], *ABk = AB + ws->oAB[k];
        double *r = rz + ws->og[k], *q = rmu + ws->oe[k];
        for (int i = 0; i < nz; i++) r[i] = g[ws->og[k] + i] + (diag[ws->og[k] + i] + delta) * zk[i];
        const RicStage *s = &ws->st[k + 1];
        for (int l = 0; l < nz; l++) {
            const double *hl = Hk + (size_t)l * nz;
            if (ni > 0) /* the pattern is Hb's */
                ric_axpy(nz, zk[l], hl, r);
            else
                for (int e = s->hcol[l]; e < s->hcol[l + 1]; e++) r[s->hrow[e]] += s->hval[e] * zk[l];
        }
        const double *Gk = GI + ws->oGI[k], *sk = sig + ws->osig[k];
        for (int i = 0; i < ni; i++) { /* G' diag(sig) G z */
            double sum = 0.0;
            for (int l = 0; l < nz; l++) sum += RIC_AT(Gk, ni, i, l) * zk[l];
            sum *= sk[i]; /* (G is row-strided: rarely used, left plain) */
            for (int l = 0; l < nz; l++) r[l] += RIC_AT(Gk, ni, i, l) * sum;
        }
        /* One pass over each column of CD and of AB for both its uses (the same operations, in
         * the same order, for each entry of r, q and rp). */
        double *rp = k < N ? rpi + ws->ob[k] : NULL;
        for (int i = 0; i < ne; i++) q[i] = e[ws->oe[k] + i];
        for (int i = 0; i < nxn; i++) rp[i] = z[ws->og[k + 1] + i] - b[ws->ob[k] + i];
        for (int c = 0; c < nz; c++) {
            const double *cdc = CDk + (size_t)c * ne, *abc = ABk + (size_t)c * nxn;
            r[c] += ric_dot(ne, cdc, mu + ws->oe[k]);
            ric_axpy(ne, zk[c], cdc, q);
            if (nxn > 0) {
                r[c] -= ric_dot(nxn, abc, pi + ws->ob[k]);
                ric_axpy(nxn, -zk[c], abc, rp);
            }
        }
        if (k > 0)
            for (int i = 0; i < nx; i++) r[i] += pi[ws->ob[k - 1] + i];
    }
    size_t total = nzt + npi + ws->oe[N + 1];
    for (size_t i = 0; i < total; i++) {
        double a = fabs(ws->res[i]);
        worst = a > worst || a != a ? a : worst;
    }
    return worst;
}

static double ric_largest(size_t n, const double *v, double start) {
    for (size_t i = 0; i < n; i++) start = fabs(v[i]) > start ? fabs(v[i]) : start;
    return start;
}

/* Iterative refinement of (z, pi, mu) as IPOPT refines its linear solves: while the residual
 * ratio |r| / (min(|sol|, RIC_MAX_COND |rhs|) + |rhs|) is above RIC_REFINE_RATIO, solve for a
 * correction with the same matrices and keep it if the ratio falls (at most RIC_REFINE_STEPS).
 * Returns the steps taken. IPOPT's constants (residual_ratio_max 1e-10, max_refinement_steps
 * 10). The rows that made the recursion inaccurate on fine meshes (the fixed touchdown state
 * through one short segment, ill-conditioned in u: ~1e9 at 250 stages) are carried now, and the
 * seed's one-mesh solves at 100, 1000 and 1600 nodes take no step; it stays as the guard (a step
 * costs ~40 % of a solve). */
#define RIC_REFINE_STEPS 10
#define RIC_REFINE_RATIO 1e-10
#define RIC_MAX_COND 1e6
static int ric_refine(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b, const double *CD,
                  const double *e, const double *GI, const double *sig, const double *diag, double delta, double *z,
                  double *pi, double *mu) {
    int N = ws->N, steps = 0;
    size_t nzt = ws->og[N + 1], npi = ws->ob[N + 1], nmu = ws->oe[N + 1], total = nzt + npi + nmu;
    double rhs = ric_largest(nmu, e, ric_largest(npi, b, ric_largest(nzt, g, 0.0)));
    double *out[3] = {z, pi, mu};
    size_t len[3] = {nzt, npi, nmu};
    double sol = ric_largest(nmu, mu, ric_largest(npi, pi, ric_largest(nzt, z, 0.0)));
    double ratio = ric_residual(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, z, pi, mu) /
                   (fmin(sol, RIC_MAX_COND * rhs) + rhs);
    double *c = ws->cor, *rz = ws->res, *rpi = rz + nzt, *rmu = rpi + npi;
    while (steps < RIC_REFINE_STEPS && ratio > RIC_REFINE_RATIO) {
        for (size_t i = 0; i < npi; i++) rpi[i] = -rpi[i]; /* the correction's b */
        ric_backward_rhs(ws, rz, AB, rpi, rmu, diag, delta);
        ric_forward(ws, rz, AB, rpi, diag, delta, c, c + nzt, c + nzt + npi);
        size_t o = 0;
        for (int j = 0; j < 3; j++)
            for (size_t i = 0; i < len[j]; i++, o++) c[o] += out[j][i];
        sol = ric_largest(total, c, 0.0);
        double next = ric_residual(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, c, c + nzt, c + nzt + npi) /
                      (fmin(sol, RIC_MAX_COND * rhs) + rhs);
        if (!(next < ratio)) break;
        o = 0;
        for (int j = 0; j < 3; j++)
            for (size_t i = 0; i < len[j]; i++, o++) out[j][i] = c[o];
        ratio = next;
        steps++;
    }
    return steps;
}

/* After a backward pass: the forward pass, the finiteness test and the refinement (0, or
 * RIC_NONFINITE). */
static int ric_finish(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                      const double *CD, const double *e, const double *GI, const double *sig,
                      const double *diag, double delta, double *z, double *pi, double *mu) {
    /* Rows passed back to x_0 and set aside there are dependent: their multipliers are 0. */
    ric_forward(ws, g, AB, b, diag, delta, z, pi, mu);
    int N = ws->N;
    if (!ric_all_finite(ws->og[N + 1], z) || !ric_all_finite(ws->ob[N + 1], pi) || !ric_all_finite(ws->oe[N + 1], mu))
        return RIC_NONFINITE;
    ws->steps = ric_refine(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, z, pi, mu);
    return 0;
}

/* Solve with a workspace made by ric_ws_create for this shape. Returns 0; k + 1 when stage k's
 * reduced Hessian is not positive definite (N + 2: x_0's); -1 when out of memory;
 * RIC_NONFINITE (-2) when the blocks or the solution hold a NaN or an infinity. */
int ric_ws_solve(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                 const double *CD, const double *e, const double *GI, const double *sig, const double *diag,
                 double delta, double rtol, double atol, double *z, double *pi, double *mu) {
    if (!ws) return -1;
    ws->factored = 0; /* a failed pass leaves the stages half updated */
    int status = ric_backward(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, rtol, atol);
    if (status != 0) return status;
    status = ric_finish(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, z, pi, mu);
    ws->factored = status == 0;
    return status;
}

/* The same matrix as the workspace's last successful ric_ws_solve (H, AB, CD, GI, sig, diag and
 * delta unchanged), a new right-hand side (g, b, e): its factors are reused (the backward pass on
 * the vectors only, the forward pass, the refinement). Returns 0, -1 without a workspace,
 * RIC_NO_FACTORS when the workspace's last ric_ws_solve failed or there was none, or
 * RIC_NONFINITE. */
int ric_ws_resolve(ric_ws *ws, const double *H, const double *g, const double *AB, const double *b,
                   const double *CD, const double *e, const double *GI, const double *sig, const double *diag,
                   double delta, double *z, double *pi, double *mu) {
    if (!ws) return -1;
    if (!ws->factored) return RIC_NO_FACTORS;
    ric_backward_rhs(ws, g, AB, b, e, diag, delta);
    return ric_finish(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, z, pi, mu);
}

/* What the workspace's last solve did (for benchmarks and tests): out[0] its refinement steps,
 * out[1] the rows it carried (eliminated at no stage), out[2] the stages they were carried
 * through, each row counted, out[3] the stages that solved them (folds, x_0's included). */
void ric_ws_stats(const ric_ws *ws, int *out) {
    out[0] = out[1] = out[2] = out[3] = 0;
    if (!ws) return;
    out[0] = ws->steps;
    for (int k = 0; k <= ws->N + 1; k++) {
        const RicStage *s = &ws->st[k];
        out[1] += s->nn, out[2] += s->nc, out[3] += s->fold;
    }
}

/* One solve (workspace made and freed inside). Shapes: nx, nu, ne, ni have N + 1 entries.
 * Returns as ric_ws_solve. */
int ric_solve(int N, const int *nx, const int *nu, const int *ne, const int *ni, const double *H,
              const double *g, const double *AB, const double *b, const double *CD, const double *e,
              const double *GI, const double *sig, const double *diag, double delta, double rtol,
              double atol, double *z, double *pi, double *mu) {
    ric_ws *ws = ric_ws_create(N, nx, nu, ne, ni);
    if (!ws) return -1;
    int status = ric_ws_solve(ws, H, g, AB, b, CD, e, GI, sig, diag, delta, rtol, atol, z, pi, mu);
    ric_ws_free(ws);
    return status;
}
