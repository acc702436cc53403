/* The stage-ordered NLP's values and derivatives in C: what optimize.stage_blocks.StageBlocks'
 * values() and derivatives() do, behind optimize/stage_eval.h's ric_evaluator, calling the
 * compiled stage functions (CasADi's generated C, one library per segment size) through their
 * entry points. docs/optimize.md, "The stage evaluations in C".
 *
 * Layouts are StageBlocks': stage k's variables z_k = w[offset[k] .. offset[k+1]) and rows
 * g[row0[k] .. row0[k+1]) (its gap rows, then its path rows) are contiguous, so each stage
 * function reads w, y and writes g, grad_f and raw in place; only the stage's J' y on z_k goes
 * through a scratch vector (it is added to the next stage's gap multipliers on x_{k+1}). The
 * cost is summed group by group, each group in stage order (StageBlocks' order), so the results
 * are the Python path's to the bit: the same generated code, the same additions.
 *
 * Python makes one evaluator per StageBlocks (ceval_new), binds the parameters before each
 * solve (ceval_bind), hands &ctx->ev (ceval_evaluator) to the C interior point and frees it with
 * ceval_free. */
#include <stdlib.h>
#include <string.h>

#include "stage_eval.h"

typedef long long ceval_int; /* CasADi's casadi_int in its generated code */
typedef int (*ceval_fn)(const double **arg, double **res, ceval_int *iw, double *w, int mem);

/* One segment size's stages, their functions, and where their derivative entries go in raw. */
typedef struct ceval_group {
    void *values;       /* (z, x_next, fixed, seg_len, seg_start) -> (gap, path, cost) */
    void *derivs;       /* (..., lam) -> (gap, path, cost, grad, AB nz, J nz, H nz, J' lam) */
    int n_stages;       /* how many stages have this size */
    const int *stages;  /* their indices, ascending (n_stages) */
    long long at[3];    /* raw offsets of the group's AB, J, H parts */
    long long nnz[3];   /* one stage's structural nonzeros of AB, J, H */
    int nz;             /* a stage's variables */
} ceval_group;

typedef struct ceval_ctx {
    ric_evaluator ev; /* first member: &ctx->ev is the evaluator */
    int n_x, n_fixed, n_seg, n_w, n_g, n_groups;
    long long n_raw; /* raw[n_raw - 2] = 0, raw[n_raw - 1] = 1: the gathers' zero and one */
    ceval_group *groups;
    ceval_fn end_values, end_derivs; /* (x_N, fixed) -> path; (..., lam) -> (path, J, H, J' lam) */
    long long end_at[2];             /* raw offsets of the end's J and H */
    long long *offset, *row0;        /* n_seg + 2 each */
    double *fixed, *seg_len, *seg_start; /* bound by ceval_bind */
    double *cost, *jt;                   /* scratch: n_seg, largest nz */
    const double **arg;
    double **res;
    ceval_int *iw;
    double *work;
} ceval_ctx;

/* One stage's inputs (z_k, x_{k+1}, fixed parameters, segment length and start, lam) and its
 * first outputs, the values (gap and path rows into g, the cost into the scratch). */
static void stage_io(ceval_ctx *c, int k, const double *w, const double *y, double *g) {
    c->arg[0] = w + c->offset[k];
    c->arg[1] = w + c->offset[k + 1];
    c->arg[2] = c->fixed;
    c->arg[3] = c->seg_len + k;
    c->arg[4] = c->seg_start + k;
    c->arg[5] = y ? y + c->row0[k] : NULL;
    c->res[0] = g + c->row0[k];
    c->res[1] = g + c->row0[k] + c->n_x;
    c->res[2] = c->cost + k;
}

/* f: each group's stage costs summed in stage order, the groups' sums in group order. */
static double total_cost(const ceval_ctx *c) {
    double f = 0.0;
    for (int gi = 0; gi < c->n_groups; gi++) {
        const ceval_group *grp = &c->groups[gi];
        if (grp->n_stages == 0) continue;
        double s = c->cost[grp->stages[0]];
        for (int j = 1; j < grp->n_stages; j++) s += c->cost[grp->stages[j]];
        f += s;
    }
    return f;
}

static int ceval_values(void *ctx, const double *w, double *f, double *g) {
    ceval_ctx *c = (ceval_ctx *)ctx;
    for (int gi = 0; gi < c->n_groups; gi++) {
        const ceval_group *grp = &c->groups[gi];
        ceval_fn fun = (ceval_fn)grp->values;
        for (int j = 0; j < grp->n_stages; j++) {
            stage_io(c, grp->stages[j], w, NULL, g);
            if (fun(c->arg, c->res, c->iw, c->work, 0)) return 1;
        }
    }
    c->arg[0] = w + c->offset[c->n_seg];
    c->arg[1] = c->fixed;
    c->res[0] = g + c->row0[c->n_seg];
    if (c->end_values(c->arg, c->res, c->iw, c->work, 0)) return 1;
    *f = total_cost(c);
    return 0;
}

static int ceval_derivatives(void *ctx, const double *w, const double *y, double *f, double *g,
                             double *grad_f, double *jt_y, double *raw) {
    ceval_ctx *c = (ceval_ctx *)ctx;
    int n_x = c->n_x;
    memset(grad_f, 0, sizeof(double) * (size_t)c->n_w);
    memset(jt_y, 0, sizeof(double) * (size_t)c->n_w);
    for (int gi = 0; gi < c->n_groups; gi++) {
        const ceval_group *grp = &c->groups[gi];
        ceval_fn fun = (ceval_fn)grp->derivs;
        for (int j = 0; j < grp->n_stages; j++) {
            int k = grp->stages[j];
            stage_io(c, k, w, y, g);
            c->res[3] = grad_f + c->offset[k];
            for (int b = 0; b < 3; b++) c->res[4 + b] = raw + grp->at[b] + j * grp->nnz[b];
            c->res[7] = c->jt;
            if (fun(c->arg, c->res, c->iw, c->work, 0)) return 1;
            /* Each entry of jt_y gets at most two terms (this stage's on z_k, the previous
             * stage's gap multipliers on x_k): their order does not change the sum. */
            double *jz = jt_y + c->offset[k], *jn = jt_y + c->offset[k + 1];
            const double *lam_gap = y + c->row0[k];
            for (int i = 0; i < grp->nz; i++) jz[i] += c->jt[i];
            for (int i = 0; i < n_x; i++) jn[i] += lam_gap[i];
        }
    }
    c->arg[0] = w + c->offset[c->n_seg];
    c->arg[1] = c->fixed;
    c->arg[2] = y + c->row0[c->n_seg];
    c->res[0] = g + c->row0[c->n_seg];
    c->res[1] = raw + c->end_at[0];
    c->res[2] = raw + c->end_at[1];
    c->res[3] = c->jt;
    if (c->end_derivs(c->arg, c->res, c->iw, c->work, 0)) return 1;
    double *jn = jt_y + c->offset[c->n_seg];
    for (int i = 0; i < n_x; i++) jn[i] += c->jt[i];
    raw[c->n_raw - 2] = 0.0;
    raw[c->n_raw - 1] = 1.0;
    *f = total_cost(c);
    return 0;
}

void ceval_free(ceval_ctx *c);

/* A new evaluator of one structure (the arrays are copied); NULL when out of memory.
 * offset, row0: n_seg + 2 entries; groups: n_groups; end_at: the raw offsets of the end's J and
 * H; n_raw: raw's length; sizes: the largest sz_arg, sz_res, sz_iw, sz_w of the functions (CasADi's work sizes). */
ceval_ctx *ceval_new(int n_x, int n_fixed, int n_seg, const long long *offset,
                     const long long *row0, int n_groups, const ceval_group *groups,
                     void *end_values, void *end_derivs, const long long *end_at,
                     long long n_raw, const long long *sizes) {
    ceval_ctx *c = (ceval_ctx *)calloc(1, sizeof(ceval_ctx));
    if (!c) return NULL;
    c->ev.ctx = c;
    c->ev.values = ceval_values;
    c->ev.derivatives = ceval_derivatives;
    c->n_x = n_x;
    c->n_fixed = n_fixed;
    c->n_seg = n_seg;
    c->n_w = (int)offset[n_seg + 1];
    c->n_g = (int)row0[n_seg + 1];
    c->n_groups = n_groups;
    c->end_values = (ceval_fn)end_values;
    c->end_derivs = (ceval_fn)end_derivs;
    c->end_at[0] = end_at[0];
    c->end_at[1] = end_at[1];
    c->n_raw = n_raw;
    int nz_max = n_x;
    size_t n_idx = (size_t)n_seg + 2;
    c->offset = (long long *)malloc(sizeof(long long) * n_idx);
    c->row0 = (long long *)malloc(sizeof(long long) * n_idx);
    c->groups = (ceval_group *)calloc((size_t)n_groups + 1, sizeof(ceval_group));
    c->fixed = (double *)calloc((size_t)n_fixed + 1, sizeof(double));
    c->seg_len = (double *)calloc(n_idx, sizeof(double));
    c->seg_start = (double *)calloc(n_idx, sizeof(double));
    c->cost = (double *)calloc(n_idx, sizeof(double));
    c->arg = (const double **)calloc((size_t)sizes[0] + 8, sizeof(double *));
    c->res = (double **)calloc((size_t)sizes[1] + 8, sizeof(double *));
    c->iw = (ceval_int *)calloc((size_t)sizes[2] + 1, sizeof(ceval_int));
    c->work = (double *)calloc((size_t)sizes[3] + 1, sizeof(double));
    if (!c->offset || !c->row0 || !c->groups || !c->fixed || !c->seg_len || !c->seg_start ||
        !c->cost || !c->arg || !c->res || !c->iw || !c->work) {
        ceval_free(c);
        return NULL;
    }
    memcpy(c->offset, offset, sizeof(long long) * n_idx);
    memcpy(c->row0, row0, sizeof(long long) * n_idx);
    for (int gi = 0; gi < n_groups; gi++) {
        ceval_group *grp = &c->groups[gi];
        *grp = groups[gi];
        int *stages = (int *)malloc(sizeof(int) * ((size_t)grp->n_stages + 1));
        if (!stages) {
            grp->stages = NULL;
            ceval_free(c);
            return NULL;
        }
        memcpy(stages, groups[gi].stages, sizeof(int) * (size_t)grp->n_stages);
        grp->stages = stages;
        if (grp->nz > nz_max) nz_max = grp->nz;
    }
    c->jt = (double *)calloc((size_t)nz_max, sizeof(double));
    if (!c->jt) {
        ceval_free(c);
        return NULL;
    }
    return c;
}

/* Bind the problem's parameters: the fixed parameters, then each segment's normalised length
 * (StageBlocks' par); segment starts are their running sum, as numpy's cumsum adds them. */
void ceval_bind(ceval_ctx *c, const double *par) {
    memcpy(c->fixed, par, sizeof(double) * (size_t)c->n_fixed);
    const double *seg = par + c->n_fixed;
    double start = 0.0;
    for (int k = 0; k < c->n_seg; k++) {
        c->seg_len[k] = seg[k];
        c->seg_start[k] = start;
        start = k == 0 ? seg[0] : start + seg[k];
    }
}

ric_evaluator *ceval_evaluator(ceval_ctx *c) { return &c->ev; }

void ceval_free(ceval_ctx *c) {
    if (!c) return;
    if (c->groups)
        for (int gi = 0; gi < c->n_groups; gi++) free((void *)c->groups[gi].stages);
    free(c->groups);
    free(c->offset);
    free(c->row0);
    free(c->fixed);
    free(c->seg_len);
    free(c->seg_start);
    free(c->cost);
    free(c->jt);
    free((void *)c->arg);
    free(c->res);
    free(c->iw);
    free(c->work);
    free(c);
}
