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
 * here) and rows left with no u (passed back). The rest of u minimises the
 * reduced Hessian, which must be positive definite (else the call returns k + 1: the caller
 * raises delta, as IPOPT does on a wrong inertia). x_0 is solved by the same step as a stage with
 * no state. Forward: x, u, then the multipliers stage by stage.
 *
 * All matrices column-major. Built by optimize/riccati.py through starship_mj/cbuild.py.
 */
#if defined(__GNUC__) && !defined(__clang__)
/* Vectorised loops do the same IEEE operations per element (no fast-math, no contraction). */
#pragma GCC optimize("O3")
#endif
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define AT(M, ld, i, j) ((M)[(size_t)(i) + (size_t)(j) * (size_t)(ld)])

/* What the backward pass keeps of one stage (or of the virtual stage of x_0). */
typedef struct {
    int nx, nu, m, rank, nr;      /* state, control, stacked rows, their rank, rows passed back */
    double *Ht;                   /* (nz x nz) Hb + [A B]' P [A B] */
    double *gt;                   /* (nz) */
    double *W;                    /* (m x (nz + 1)) the stacked rows' LU factors (in place) */
    int *perm, *cperm;            /* (m) stack row of each pivot row, (nu) u of each column */
    double *Kt, *kt;              /* u = Kt x + kt */
    double *P, *p;                /* cost-to-go of x_k */
    double *G, *h;                /* (nr x nx), (nr): rows passed back */
    double *mem, *pool;           /* the stage's arena, and where its free part starts */
} Stage;

static void *take(double **pool, size_t count) {
    void *at = *pool;
    *pool += count;
    return at;
}

/* In-place lower Cholesky of S (n x n); 0 when not positive definite. */
static int cholesky(int n, double *S) {
    for (int j = 0; j < n; j++) {
        double d = AT(S, n, j, j);
        for (int l = 0; l < j; l++) d -= AT(S, n, j, l) * AT(S, n, j, l);
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        AT(S, n, j, j) = d;
        for (int i = j + 1; i < n; i++) {
            double s = AT(S, n, i, j);
            for (int l = 0; l < j; l++) s -= AT(S, n, i, l) * AT(S, n, j, l);
            AT(S, n, i, j) = s / d;
        }
    }
    return 1;
}

/* X (n x c) <- S^-1 X with S = L L' from cholesky(). */
static void chol_solve(int n, const double *L, int c, double *X) {
    for (int col = 0; col < c; col++) {
        double *x = X + (size_t)col * (size_t)n;
        for (int i = 0; i < n; i++) {
            double s = x[i];
            for (int l = 0; l < i; l++) s -= AT(L, n, i, l) * x[l];
            x[i] = s / AT(L, n, i, i);
        }
        for (int i = n - 1; i >= 0; i--) {
            double s = x[i];
            for (int l = i + 1; l < n; l++) s -= AT(L, n, l, i) * x[l];
            x[i] = s / AT(L, n, i, i);
        }
    }
}

/* The backward step of one stage. In: Ht, gt and the stacked rows W = [C | D | e] (m x (nz + 1),
 * column-major, kept: its LU factors serve the multipliers). Gaussian elimination on D, row by
 * row with column pivoting (each row's largest remaining u entry; a row whose largest is below
 * rtol times D's largest entry, or atol, is set aside) splits the rows: `rank` pivot rows fix the
 * basic controls u_B = KB x + kB + M u_N,
 * the others (D part eliminated) are passed back as G x + h = 0. The reduced quadratic in (x, u_N)
 * then gives u_N = L x + l (Cholesky of its u_N block). Out: u = Kt x + kt, P, p, G, h; 0, or -1
 * when the reduced Hessian is not positive definite. */
static int stage_backward(Stage *st, double *W, double **pool, double rtol, double atol) {
    int nx = st->nx, nu = st->nu, m = st->m, nz = nx + nu;
    double *Ht = st->Ht, *gt = st->gt;
    int *rp = st->perm, *cp = st->cperm;
    for (int i = 0; i < m; i++) rp[i] = i;
    for (int j = 0; j < nu; j++) cp[j] = j;
    /* Row by row: row k's largest u entry (from column k on) is its pivot; a row whose largest
     * entry is below the rank test is dependent in u and goes to the end (passed back). */
    int rank = 0, end = m;
    double first = 0.0; /* the rank test is relative to D's largest entry */
    for (int j = 0; j < nu; j++)
        for (int i = 0; i < m; i++) first = fmax(first, fabs(AT(W, m, i, nx + j)));
    for (int k = 0; k < nu && k < end;) {
        int ip = k, jp = k;
        double best = -1.0;
        for (int j = k; j < nu; j++) {
            double a = fabs(AT(W, m, k, nx + j));
            if (a > best) best = a, jp = j;
        }
        if (best <= rtol * first || best <= atol) {
            end--; /* swap row k with the last undecided row and look again */
            ip = end;
            for (int c = 0; c <= nz; c++) {
                double t = AT(W, m, k, c);
                AT(W, m, k, c) = AT(W, m, ip, c);
                AT(W, m, ip, c) = t;
            }
            int t = rp[k];
            rp[k] = rp[ip], rp[ip] = t;
            continue;
        }
        if (jp != k) {
            for (int i = 0; i < m; i++) {
                double t = AT(W, m, i, nx + k);
                AT(W, m, i, nx + k) = AT(W, m, i, nx + jp);
                AT(W, m, i, nx + jp) = t;
            }
            int t = cp[k];
            cp[k] = cp[jp], cp[jp] = t;
        }
        double piv = AT(W, m, k, nx + k);
        for (int i = k + 1; i < m; i++) AT(W, m, i, nx + k) /= piv;
        for (int c = 0; c <= nz; c++) {
            if (c >= nx && c <= nx + k) continue;
            double wk = AT(W, m, k, c);
            if (wk == 0.0) continue;
            for (int i = k + 1; i < m; i++) AT(W, m, i, c) -= AT(W, m, i, nx + k) * wk;
        }
        rank++;
        k++;
    }
    st->rank = rank;
    int nv = nu - rank, nt = nx + nv + 1; /* reduced coordinates: x, u_N, affine */
    /* Rows passed back. */
    st->nr = m - rank;
    st->G = take(pool, (size_t)st->nr * nx);
    st->h = take(pool, (size_t)st->nr);
    for (int i = rank; i < m; i++) {
        for (int c = 0; c < nx; c++) AT(st->G, st->nr, i - rank, c) = AT(W, m, i, c);
        st->h[i - rank] = AT(W, m, i, nz);
    }
    /* X = -U11^-1 [C1 | U12 | e1] (rank x nt): u_B = X [x; u_N; 1] (column-oriented). */
    double *X = take(pool, (size_t)rank * nt);
    for (int t = 0; t < nt; t++) {
        int c = t < nx ? t : (t < nx + nv ? nx + rank + (t - nx) : nz);
        double *xc = X + (size_t)t * rank;
        for (int i = 0; i < rank; i++) xc[i] = -AT(W, m, i, c);
        for (int i = rank - 1; i >= 0; i--) {
            const double *ui = W + (size_t)(nx + i) * m;
            double xi = xc[i] / ui[i];
            xc[i] = xi;
            for (int r = 0; r < i; r++) xc[r] -= ui[r] * xi;
        }
    }
    /* Hp, gp: Ht and gt in the order [x, u_B, u_N]. */
    double *Hp = take(pool, (size_t)nz * nz), *gp = take(pool, (size_t)nz);
    int *zp = st->cperm + nu; /* z index of each permuted position */
    for (int i = 0; i < nx; i++) zp[i] = i;
    for (int j = 0; j < nu; j++) zp[nx + j] = nx + cp[j];
    for (int c = 0; c < nz; c++) {
        const double *hc = Ht + (size_t)zp[c] * nz;
        double *pc = Hp + (size_t)c * nz;
        for (int r = 0; r < nz; r++) pc[r] = hc[zp[r]];
    }
    for (int r = 0; r < nz; r++) gp[r] = gt[zp[r]];
    /* Y = Hp T + [0 .. 0 | gp] (nz x nt), T = d[x; u_B; u_N] / d[x; u_N; 1]; Hr = T' Y. */
    double *Y = take(pool, (size_t)nz * nt);
    for (int t = 0; t < nt; t++) {
        double *yc = Y + (size_t)t * nz;
        int src = t < nx ? t : nx + rank + (t - nx);
        memcpy(yc, t < nt - 1 ? Hp + (size_t)src * nz : gp, sizeof(double) * (size_t)nz);
        const double *xc = X + (size_t)t * rank;
        for (int l = 0; l < rank; l++) {
            double f = xc[l];
            const double *hc = Hp + (size_t)(nx + l) * nz;
            for (int r = 0; r < nz; r++) yc[r] += hc[r] * f;
        }
    }
    double *Hr = take(pool, (size_t)nt * nt);
    for (int t = 0; t < nt; t++) {
        const double *yc = Y + (size_t)t * nz, *yb = yc + nx;
        for (int a = 0; a < nt - 1; a++) {
            const double *xa = X + (size_t)a * rank;
            double sum = yc[a < nx ? a : nx + rank + (a - nx)];
            for (int l = 0; l < rank; l++) sum += xa[l] * yb[l];
            AT(Hr, nt, a, t) = sum;
        }
    }
    /* u_N = Lx x + l with S = Hr[uN, uN], [Lx | l] = -S^-1 Hr[uN, x | 1]. */
    double *S = take(pool, (size_t)nv * nv);
    double *V = take(pool, (size_t)nv * (nx + 1));
    for (int c = 0; c < nv; c++)
        for (int r = 0; r < nv; r++) AT(S, nv, r, c) = 0.5 * (AT(Hr, nt, nx + r, nx + c) + AT(Hr, nt, nx + c, nx + r));
    if (nv > 0 && !cholesky(nv, S)) return -1;
    for (int c = 0; c <= nx; c++) {
        int tc = c < nx ? c : nt - 1;
        for (int r = 0; r < nv; r++) AT(V, nv, r, c) = -AT(Hr, nt, nx + r, tc);
    }
    if (nv > 0) chol_solve(nv, S, nx + 1, V);
    /* P = Hxx + Hx,uN Lx (symmetrised), p = hx + Hx,uN l. */
    for (int c = 0; c <= nx; c++) {
        int tc = c < nx ? c : nt - 1;
        for (int r = 0; r < nx; r++) {
            double sum = AT(Hr, nt, r, tc);
            for (int l = 0; l < nv; l++) sum += AT(Hr, nt, r, nx + l) * AT(V, nv, l, c);
            if (c < nx)
                AT(st->P, nx, r, c) = sum;
            else
                st->p[r] = sum;
        }
    }
    for (int c = 0; c < nx; c++)
        for (int r = c + 1; r < nx; r++) {
            double sum = 0.5 * (AT(st->P, nx, r, c) + AT(st->P, nx, c, r));
            AT(st->P, nx, r, c) = AT(st->P, nx, c, r) = sum;
        }
    /* Closed loop in the original u order: u_N = V [x; 1], u_B = X [x; V [x; 1]; 1]. */
    for (int c = 0; c <= nx; c++) {
        for (int j = 0; j < nv; j++) {
            double vj = AT(V, nv, j, c);
            if (c < nx)
                AT(st->Kt, nu, cp[rank + j], c) = vj;
            else
                st->kt[cp[rank + j]] = vj;
        }
        int tc = c < nx ? c : nt - 1;
        for (int i = 0; i < rank; i++) {
            double sum = AT(X, rank, i, tc);
            for (int j = 0; j < nv; j++) sum += AT(X, rank, i, nx + j) * AT(V, nv, j, c);
            if (c < nx)
                AT(st->Kt, nu, cp[i], c) = sum;
            else
                st->kt[cp[i]] = sum;
        }
    }
    st->W = W;
    return 0;
}

/* Multipliers of a stage's stacked rows (m, stack order) from u's stationarity on the basic
 * controls and those of its rows passed back (nu_back, nr): y = P' L^-T [eta; nu_back] with
 * U11' eta = -r_uB. */
static void stage_multipliers(const Stage *st, const double *x, const double *u, const double *nu_back,
                              double *y, double **pool) {
    int nx = st->nx, nu = st->nu, m = st->m, rank = st->rank, nz = nx + nu;
    const double *W = st->W;
    double *t = take(pool, (size_t)m + 1);
    double *ru = take(pool, (size_t)nu + 1);
    for (int r = 0; r < nu; r++) ru[r] = st->gt[nx + r];
    for (int l = 0; l < nz; l++) {
        double zl = l < nx ? x[l] : u[l - nx];
        if (zl == 0.0) continue;
        const double *hc = st->Ht + (size_t)l * nz + nx;
        for (int r = 0; r < nu; r++) ru[r] += hc[r] * zl;
    }
    for (int i = 0; i < rank; i++) {
        double sum = -ru[st->cperm[i]];
        for (int l = 0; l < i; l++) sum -= AT(W, m, l, nx + i) * t[l];
        t[i] = sum / AT(W, m, i, nx + i);
    }
    for (int i = 0; i < rank; i++) {
        double sum = 0.0;
        for (int l = rank; l < m; l++) sum += AT(W, m, l, nx + i) * nu_back[l - rank];
        t[i] -= sum;
    }
    for (int i = rank - 1; i >= 0; i--) {
        double sum = t[i];
        for (int l = i + 1; l < rank; l++) sum -= AT(W, m, l, nx + i) * t[l];
        t[i] = sum;
    }
    for (int i = rank; i < m; i++) t[i] = nu_back[i - rank];
    for (int i = 0; i < m; i++) y[st->perm[i]] = t[i];
}

/* Each stage's own arena: everything its backward step, its multipliers and its rows take. */
static int stage_alloc(Stage *s, int nxn) {
    size_t nx = (size_t)s->nx, nu = (size_t)s->nu, m = (size_t)s->m, nz = nx + nu;
    size_t count = nz * nz + nz + nu * nx + nu + nx * nx + nx    /* Ht, gt, Kt, kt, P, p */
                   + (size_t)nxn * (nz + 1) + m * (nz + 1)       /* PAB, rows */
                   + m * nx + m + m * (nz + 1) + nz * (nz + 1)   /* G, h, X, Y */
                   + (nz + 1) * (nz + 1) + nu * nu + nu * (nx + 1) /* Hr, S, V */
                   + nz * nz + nz                                 /* Hp, gp */
                   + m + nu + 64;                                 /* multipliers */
    s->mem = malloc(sizeof(double) * count);
    s->perm = malloc(sizeof(int) * (m + nu + nz + 1));
    s->cperm = s->perm + m;
    return s->mem != NULL && s->perm != NULL;
}

/* Returns 0; k + 1 when stage k's reduced Hessian is not positive definite (N + 2: x_0's);
 * -1 when out of memory. Shapes: nx, nu, ne, ni have N + 1 entries. */
int ric_solve(int N, const int *nx, const int *nu, const int *ne, const int *ni, const double *H,
              const double *g, const double *AB, const double *b, const double *CD, const double *e,
              const double *GI, const double *sig, const double *diag, double delta, double rtol,
              double atol, double *z, double *pi, double *mu) {
    Stage *st = calloc((size_t)N + 2, sizeof(Stage));
    size_t *oH = malloc(sizeof(size_t) * 8 * ((size_t)N + 2));
    if (!st || !oH) {
        free(st), free(oH);
        return -1;
    }
    size_t *og = oH + N + 2, *oAB = og + N + 2, *ob = oAB + N + 2, *oCD = ob + N + 2;
    size_t *oe = oCD + N + 2, *oGI = oe + N + 2, *osig = oGI + N + 2;
    oH[0] = og[0] = oAB[0] = ob[0] = oCD[0] = oe[0] = oGI[0] = osig[0] = 0;
    for (int j = 0; j <= N; j++) {
        size_t nzj = (size_t)(nx[j] + nu[j]), nxn = j < N ? (size_t)nx[j + 1] : 0;
        oH[j + 1] = oH[j] + nzj * nzj, og[j + 1] = og[j] + nzj;
        oAB[j + 1] = oAB[j] + nxn * nzj, ob[j + 1] = ob[j] + nxn;
        oCD[j + 1] = oCD[j] + (size_t)ne[j] * nzj, oe[j + 1] = oe[j] + (size_t)ne[j];
        oGI[j + 1] = oGI[j] + (size_t)ni[j] * nzj, osig[j + 1] = osig[j] + (size_t)ni[j];
    }
    int status = 0, mmax = 1;
    /* Backward. */
    for (int k = N; k >= 0 && status == 0; k--) {
        Stage *s = &st[k + 1];
        int nz = nx[k] + nu[k], nxn = k < N ? nx[k + 1] : 0;
        s->nx = nx[k], s->nu = nu[k];
        s->m = ne[k] + (k < N ? st[k + 2].nr : 0);
        mmax = s->m > mmax ? s->m : mmax;
        if (!stage_alloc(s, nxn)) {
            status = -1;
            break;
        }
        double *pool = s->mem;
        int m = s->m;
        s->Ht = take(&pool, (size_t)nz * nz);
        s->gt = take(&pool, (size_t)nz);
        s->Kt = take(&pool, (size_t)nu[k] * nx[k]);
        s->kt = take(&pool, (size_t)nu[k]);
        s->P = take(&pool, (size_t)nx[k] * nx[k]);
        s->p = take(&pool, (size_t)nx[k]);
        double *rows = take(&pool, (size_t)m * (nz + 1));
        memcpy(s->Ht, H + oH[k], sizeof(double) * (size_t)nz * nz);
        memcpy(s->gt, g + og[k], sizeof(double) * (size_t)nz);
        for (int i = 0; i < nz; i++) AT(s->Ht, nz, i, i) += diag[og[k] + i] + delta;
        const double *Gk = GI + oGI[k];
        for (int r = 0; r < ni[k]; r++) { /* G' diag(sig) G */
            double w = sig[osig[k] + r];
            for (int c = 0; c < nz; c++) {
                double gc = w * AT(Gk, ni[k], r, c);
                if (gc == 0.0) continue;
                for (int i = 0; i < nz; i++) AT(s->Ht, nz, i, c) += gc * AT(Gk, ni[k], r, i);
            }
        }
        for (int c = 0; c < nz; c++)
            for (int i = 0; i < ne[k]; i++) AT(rows, m, i, c) = AT(CD + oCD[k], ne[k], i, c);
        for (int i = 0; i < ne[k]; i++) AT(rows, m, i, nz) = e[oe[k] + i];
        if (k < N) {
            const Stage *n1 = &st[k + 2];
            const double *ABk = AB + oAB[k], *bk = b + ob[k];
            double *PAB = take(&pool, (size_t)nxn * (nz + 1));
            /* PAB = P [A B | b] + [0 | p]; Ht += [A B]' P [A B]; gt += [A B]' (P b + p). */
            for (int c = 0; c <= nz; c++)
                for (int r = 0; r < nxn; r++) {
                    double sum = c < nz ? 0.0 : n1->p[r];
                    for (int l = 0; l < nxn; l++)
                        sum += AT(n1->P, nxn, l, r) * (c < nz ? AT(ABk, nxn, l, c) : bk[l]);
                    AT(PAB, nxn, r, c) = sum;
                }
            for (int c = 0; c <= nz; c++)
                for (int r = 0; r < nz; r++) {
                    double sum = 0.0;
                    for (int l = 0; l < nxn; l++) sum += AT(ABk, nxn, l, r) * AT(PAB, nxn, l, c);
                    if (c < nz)
                        AT(s->Ht, nz, r, c) += sum;
                    else
                        s->gt[r] += sum;
                }
            /* Rows passed back by k + 1: G (A x + B u + b) + h. */
            for (int i = 0; i < n1->nr; i++)
                for (int c = 0; c <= nz; c++) {
                    double sum = c < nz ? 0.0 : n1->h[i];
                    for (int l = 0; l < nxn; l++)
                        sum += AT(n1->G, n1->nr, i, l) * (c < nz ? AT(ABk, nxn, l, c) : bk[l]);
                    AT(rows, m, ne[k] + i, c) = sum;
                }
        }
        s->pool = pool;
        if (stage_backward(s, rows, &s->pool, rtol, atol) != 0) status = k + 1;
    }
    Stage *v = &st[0];
    if (status == 0) { /* x_0: a stage with no state, H = P_0, rows = those passed back. */
        Stage *s0 = &st[1];
        int n0 = nx[0];
        v->nx = 0, v->nu = n0, v->m = s0->nr;
        mmax = v->m > mmax ? v->m : mmax;
        if (!stage_alloc(v, 0)) status = -1;
    }
    if (status == 0) {
        Stage *s0 = &st[1];
        int n0 = nx[0], m = v->m;
        double *pool = v->mem;
        v->Ht = take(&pool, (size_t)n0 * n0);
        v->gt = take(&pool, (size_t)n0);
        v->Kt = take(&pool, 0);
        v->kt = take(&pool, (size_t)n0);
        v->P = take(&pool, 0);
        v->p = take(&pool, 0);
        double *rows = take(&pool, (size_t)m * (n0 + 1));
        memcpy(v->Ht, s0->P, sizeof(double) * (size_t)n0 * n0);
        memcpy(v->gt, s0->p, sizeof(double) * (size_t)n0);
        for (int i = 0; i < m; i++) {
            for (int c = 0; c < n0; c++) AT(rows, m, i, c) = AT(s0->G, s0->nr, i, c);
            AT(rows, m, i, n0) = s0->h[i];
        }
        v->pool = pool;
        if (stage_backward(v, rows, &v->pool, rtol, atol) != 0) status = N + 2;
    }
    double *buf = status == 0 ? malloc(sizeof(double) * 3 * ((size_t)mmax + 1)) : NULL;
    if (status == 0 && buf == NULL) status = -1;
    if (status == 0) { /* Forward: primal, then multipliers. */
        double *zero = buf, *yv = buf + mmax + 1, *ystack = buf + 2 * (mmax + 1);
        memset(zero, 0, sizeof(double) * (size_t)(mmax + 1));
        memcpy(z, v->kt, sizeof(double) * (size_t)nx[0]);
        stage_multipliers(v, NULL, z, zero, yv, &v->pool); /* yv: multipliers of x_0's rows */
        size_t oz = 0, opi = 0, omu = 0;
        for (int k = 0; k <= N; k++) {
            Stage *s = &st[k + 1];
            int nz = nx[k] + nu[k];
            double *xk = z + oz, *uk = z + oz + nx[k];
            for (int r = 0; r < nu[k]; r++) {
                double sum = s->kt[r];
                for (int l = 0; l < nx[k]; l++) sum += AT(s->Kt, nu[k], r, l) * xk[l];
                uk[r] = sum;
            }
            stage_multipliers(s, xk, uk, yv, ystack, &s->pool);
            memcpy(mu + omu, ystack, sizeof(double) * (size_t)ne[k]);
            omu += (size_t)ne[k];
            if (k < N) {
                const Stage *n1 = &st[k + 2];
                int nxn = nx[k + 1];
                double *xn = z + oz + nz;
                const double *ABk = AB + oAB[k];
                for (int r = 0; r < nxn; r++) {
                    double sum = b[ob[k] + r];
                    for (int l = 0; l < nz; l++) sum += AT(ABk, nxn, r, l) * xk[l];
                    xn[r] = sum;
                }
                /* pi_k = -(P x_{k+1} + p + G' nu_{k+1}). */
                const double *nun = ystack + ne[k];
                for (int r = 0; r < nxn; r++) {
                    double sum = n1->p[r];
                    for (int l = 0; l < nxn; l++) sum += AT(n1->P, nxn, r, l) * xn[l];
                    for (int l = 0; l < n1->nr; l++) sum += AT(n1->G, n1->nr, l, r) * nun[l];
                    pi[opi + r] = -sum;
                }
                memcpy(yv, nun, sizeof(double) * (size_t)n1->nr);
                opi += (size_t)nxn;
            }
            oz += (size_t)nz;
        }
    }
    for (int k = 0; k <= N + 1; k++) free(st[k].mem), free(st[k].perm);
    free(st), free(oH), free(buf);
    return status;
}
