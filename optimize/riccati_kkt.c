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
 * dynamics, join the stage's rows; a pivoted QR of their u-part splits them into rank rows that
 * fix part of u (eliminated here) and rows in x only (passed back). The rest of u minimises the
 * reduced Hessian, which must be positive definite (else the call returns k + 1: the caller
 * raises delta, as IPOPT does on a wrong inertia). x_0 is solved by the same step as a stage with
 * no state. Forward: x, u, then the multipliers stage by stage.
 *
 * All matrices column-major. Built by optimize/riccati.py through starship_mj/cbuild.py.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define AT(M, ld, i, j) ((M)[(size_t)(i) + (size_t)(j) * (size_t)(ld)])

/* What the backward pass keeps of one stage (or of the virtual stage of x_0). */
typedef struct {
    int nx, nu, m, rank, nr;      /* state, control, stacked rows, their rank, rows passed back */
    double *Ht;                   /* (nz x nz) Hb + [A B]' P [A B] */
    double *gt;                   /* (nz) */
    double *Q;                    /* (nu x nu) orthogonal factor of the rows' u-part */
    double *R;                    /* (nu x m) its triangular factor (pivoted columns) */
    int *perm;                    /* (m) row of the stack in each pivoted column */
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

/* Householder QR with column pivoting of M (nr x nc, leading dimension nr), in place; the rank is
 * where the largest remaining column norm falls below rtol times the first one (or atol). */
static int qr_pivoted(int nr, int nc, double *M, int *perm, double *tau, double rtol, double atol) {
    int kmax = nr < nc ? nr : nc, rank = 0;
    double first = 0.0;
    for (int j = 0; j < nc; j++) perm[j] = j;
    for (int k = 0; k < kmax; k++) {
        int best = k;
        double best_norm = -1.0;
        for (int j = k; j < nc; j++) {
            double s = 0.0;
            for (int i = k; i < nr; i++) s += AT(M, nr, i, j) * AT(M, nr, i, j);
            if (s > best_norm) {
                best_norm = s;
                best = j;
            }
        }
        best_norm = sqrt(best_norm);
        if (k == 0) first = best_norm;
        if (best_norm <= rtol * first || best_norm <= atol) break;
        if (best != k) {
            for (int i = 0; i < nr; i++) {
                double t = AT(M, nr, i, k);
                AT(M, nr, i, k) = AT(M, nr, i, best);
                AT(M, nr, i, best) = t;
            }
            int t = perm[k];
            perm[k] = perm[best];
            perm[best] = t;
        }
        double alpha = AT(M, nr, k, k), xnorm = 0.0;
        for (int i = k + 1; i < nr; i++) xnorm += AT(M, nr, i, k) * AT(M, nr, i, k);
        if (xnorm == 0.0) {
            tau[k] = 0.0;
        } else {
            double beta = -copysign(sqrt(alpha * alpha + xnorm), alpha);
            tau[k] = (beta - alpha) / beta;
            for (int i = k + 1; i < nr; i++) AT(M, nr, i, k) /= (alpha - beta);
            AT(M, nr, k, k) = beta;
            for (int j = k + 1; j < nc; j++) {
                double s = AT(M, nr, k, j);
                for (int i = k + 1; i < nr; i++) s += AT(M, nr, i, k) * AT(M, nr, i, j);
                s *= tau[k];
                AT(M, nr, k, j) -= s;
                for (int i = k + 1; i < nr; i++) AT(M, nr, i, j) -= s * AT(M, nr, i, k);
            }
        }
        rank++;
    }
    return rank;
}

/* Q (nr x nr) of the first `rank` reflectors stored below M's diagonal. */
static void form_q(int nr, int rank, const double *M, const double *tau, double *Q) {
    memset(Q, 0, sizeof(double) * (size_t)nr * (size_t)nr);
    for (int i = 0; i < nr; i++) AT(Q, nr, i, i) = 1.0;
    for (int k = rank - 1; k >= 0; k--) {
        if (tau[k] == 0.0) continue;
        for (int j = 0; j < nr; j++) {
            double s = AT(Q, nr, k, j);
            for (int i = k + 1; i < nr; i++) s += AT(M, nr, i, k) * AT(Q, nr, i, j);
            s *= tau[k];
            AT(Q, nr, k, j) -= s;
            for (int i = k + 1; i < nr; i++) AT(Q, nr, i, j) -= s * AT(M, nr, i, k);
        }
    }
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

/* The backward step of one stage: Ht, gt and the stacked rows [Cs | Ds | es] (m x (nx + nu + 1),
 * leading dimension m) in; its Kt, kt, P, p and rows passed back out. 0, or -1 when the reduced
 * Hessian is not positive definite. */
static int stage_backward(Stage *st, double *rows, double **pool, double rtol, double atol) {
    int nx = st->nx, nu = st->nu, m = st->m, nz = nx + nu;
    double *Ht = st->Ht, *gt = st->gt;
    double *tau = take(pool, (size_t)(nu > 0 ? nu : 1));
    /* D^T (nu x m), pivoted QR. */
    double *R = st->R;
    for (int i = 0; i < m; i++)
        for (int c = 0; c < nu; c++) AT(R, nu, c, i) = AT(rows, m, i, nx + c);
    int rank = nu > 0 && m > 0 ? qr_pivoted(nu, m, R, st->perm, tau, rtol, atol) : 0;
    if (nu == 0 || m == 0)
        for (int i = 0; i < m; i++) st->perm[i] = i;
    st->rank = rank;
    if (nu > 0) form_q(nu, rank, R, tau, st->Q);
    /* Y = R11^-T [C1 | e1] (rank x (nx + 1)). */
    double *Y = take(pool, (size_t)(rank * (nx + 1) + 1));
    for (int c = 0; c <= nx; c++) {
        int src = c < nx ? c : nx + nu;
        for (int i = 0; i < rank; i++) {
            double s = AT(rows, m, st->perm[i], src);
            for (int l = 0; l < i; l++) s -= AT(R, nu, l, i) * AT(Y, rank, l, c);
            AT(Y, rank, i, c) = s / AT(R, nu, i, i);
        }
    }
    /* Rows passed back: C2 - R12' Y. */
    st->nr = m - rank;
    st->G = take(pool, (size_t)(st->nr * nx + 1));
    st->h = take(pool, (size_t)(st->nr + 1));
    for (int i = rank; i < m; i++) {
        for (int c = 0; c <= nx; c++) {
            int src = c < nx ? c : nx + nu;
            double s = AT(rows, m, st->perm[i], src);
            for (int l = 0; l < rank; l++) s -= AT(R, nu, l, i) * AT(Y, rank, l, c);
            if (c < nx)
                AT(st->G, st->nr, i - rank, c) = s;
            else
                st->h[i - rank] = s;
        }
    }
    /* u = K x + k + Z v with K = -Q1 Y_C, k = -Q1 Y_e, Z = Q2. */
    double *K = st->Kt, *k = st->kt, *Q = st->Q;
    for (int c = 0; c <= nx; c++)
        for (int r = 0; r < nu; r++) {
            double s = 0.0;
            for (int l = 0; l < rank; l++) s -= AT(Q, nu, r, l) * AT(Y, rank, l, c);
            if (c < nx)
                AT(K, nu, r, c) = s;
            else
                k[r] = s;
        }
    int nv = nu - rank;
    if (nv > 0) {
        /* W = Huu [K k] + [Hux gu] (nu x (nx + 1)); Hvv = Z' Huu Z; [Hvx hv] = Z' W. */
        double *W = take(pool, (size_t)(nu * (nx + 1)));
        for (int c = 0; c <= nx; c++)
            for (int r = 0; r < nu; r++) {
                double s = c < nx ? AT(Ht, nz, nx + r, c) : gt[nx + r];
                for (int l = 0; l < nu; l++)
                    s += AT(Ht, nz, nx + r, nx + l) * (c < nx ? AT(K, nu, l, c) : k[l]);
                AT(W, nu, r, c) = s;
            }
        double *HZ = take(pool, (size_t)(nu * nv));
        for (int c = 0; c < nv; c++)
            for (int r = 0; r < nu; r++) {
                double s = 0.0;
                for (int l = 0; l < nu; l++) s += AT(Ht, nz, nx + r, nx + l) * AT(Q, nu, l, rank + c);
                AT(HZ, nu, r, c) = s;
            }
        double *S = take(pool, (size_t)(nv * nv));
        for (int c = 0; c < nv; c++)
            for (int r = 0; r < nv; r++) {
                double s = 0.0;
                for (int l = 0; l < nu; l++) s += AT(Q, nu, l, rank + r) * AT(HZ, nu, l, c);
                AT(S, nv, r, c) = s;
            }
        for (int c = 0; c < nv; c++)
            for (int r = c + 1; r < nv; r++) AT(S, nv, r, c) = AT(S, nv, c, r);
        if (!cholesky(nv, S)) return -1;
        double *V = take(pool, (size_t)(nv * (nx + 1)));
        for (int c = 0; c <= nx; c++)
            for (int r = 0; r < nv; r++) {
                double s = 0.0;
                for (int l = 0; l < nu; l++) s += AT(Q, nu, l, rank + r) * AT(W, nu, l, c);
                AT(V, nv, r, c) = -s;
            }
        chol_solve(nv, S, nx + 1, V);
        for (int c = 0; c <= nx; c++)
            for (int r = 0; r < nu; r++) {
                double s = 0.0;
                for (int l = 0; l < nv; l++) s += AT(Q, nu, r, rank + l) * AT(V, nv, l, c);
                if (c < nx)
                    AT(K, nu, r, c) += s;
                else
                    k[r] += s;
            }
    }
    /* P = [I; Kt]' Ht [I; Kt], p = [I; Kt]' (Ht [0; kt] + gt). */
    double *T = take(pool, (size_t)(nz * (nx + 1)));
    for (int c = 0; c <= nx; c++)
        for (int r = 0; r < nz; r++) {
            double s = c < nx ? AT(Ht, nz, r, c) : gt[r];
            for (int l = 0; l < nu; l++)
                s += AT(Ht, nz, r, nx + l) * (c < nx ? AT(K, nu, l, c) : k[l]);
            AT(T, nz, r, c) = s;
        }
    for (int c = 0; c <= nx; c++)
        for (int r = 0; r < nx; r++) {
            double s = AT(T, nz, r, c);
            for (int l = 0; l < nu; l++) s += AT(K, nu, l, r) * AT(T, nz, nx + l, c);
            if (c < nx)
                AT(st->P, nx, r, c) = s;
            else
                st->p[r] = s;
        }
    for (int c = 0; c < nx; c++)
        for (int r = c + 1; r < nx; r++) {
            double s = 0.5 * (AT(st->P, nx, r, c) + AT(st->P, nx, c, r));
            AT(st->P, nx, r, c) = AT(st->P, nx, c, r) = s;
        }
    return 0;
}

/* Multipliers of a stage's stacked rows from u's stationarity and those of its rows passed back
 * (nu_back, nr of them): y (m) in stack order. */
static void stage_multipliers(const Stage *st, const double *x, const double *u, const double *nu_back,
                              double *y, double **pool) {
    int nx = st->nx, nu = st->nu, m = st->m, rank = st->rank, nz = nx + nu;
    double *t = take(pool, (size_t)(m + 1));
    double *ru = take(pool, (size_t)(nu + 1));
    for (int r = 0; r < nu; r++) {
        double s = st->gt[nx + r];
        for (int l = 0; l < nx; l++) s += AT(st->Ht, nz, nx + r, l) * x[l];
        for (int l = 0; l < nu; l++) s += AT(st->Ht, nz, nx + r, nx + l) * u[l];
        ru[r] = s;
    }
    /* t1 = -Q1' ru - R12 nu_back, then R11 eta = t1. */
    for (int i = 0; i < rank; i++) {
        double s = 0.0;
        for (int l = 0; l < nu; l++) s -= AT(st->Q, nu, l, i) * ru[l];
        for (int l = 0; l < st->nr; l++) s -= AT(st->R, nu, i, rank + l) * nu_back[l];
        t[i] = s;
    }
    for (int i = rank - 1; i >= 0; i--) {
        double s = t[i];
        for (int l = i + 1; l < rank; l++) s -= AT(st->R, nu, i, l) * t[l];
        t[i] = s / AT(st->R, nu, i, i);
    }
    for (int i = rank; i < m; i++) t[i] = nu_back[i - rank];
    for (int i = 0; i < m; i++) y[st->perm[i]] = t[i];
}

/* Each stage's own arena: everything its backward step, its multipliers and its rows take. */
static int stage_alloc(Stage *s, int nxn) {
    size_t nx = (size_t)s->nx, nu = (size_t)s->nu, m = (size_t)s->m, nz = nx + nu;
    size_t count = nz * nz + nz + nu * nu + nu * m + nu * nx + nu + nx * nx + nx  /* kept */
                   + (size_t)nxn * (nz + 1) + m * (nz + 1)                      /* PAB, rows */
                   + nu + m * (nx + 1) + m * nx + m + 2 * nu * (nx + 1) + 2 * nu * nu
                   + nz * (nx + 1) + m + nu + 64;
    s->mem = malloc(sizeof(double) * count);
    s->perm = malloc(sizeof(int) * (m + 1));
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
        s->Q = take(&pool, (size_t)nu[k] * nu[k]);
        s->R = take(&pool, (size_t)nu[k] * m);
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
                        sum += AT(n1->P, nxn, r, l) * (c < nz ? AT(ABk, nxn, l, c) : bk[l]);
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
        v->Q = take(&pool, (size_t)n0 * n0);
        v->R = take(&pool, (size_t)n0 * m);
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
