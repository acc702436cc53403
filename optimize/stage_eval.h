/* How the interior point in C evaluates the stage-ordered NLP (docs/optimize.md, "A solver of our
 * own"). One evaluator per optimize.stage_blocks.StageBlocks structure; the layouts are
 * StageBlocks':
 *   w      (n_w)   the stage-ordered variables, z_k = [x_k; u_k], the last stage x_N alone;
 *   g, y   (n_g)   the rows (per stage: gap rows, path equalities, path rows >= 0) and their
 *                  multipliers;
 *   grad_f (n_w)   the cost's gradient;
 *   jt_y   (n_w)   J(w)' y;
 *   raw    (n_raw) the derivative entries StageBlocks.derivatives writes (Evaluation.raw): the
 *                  source of the gathers into the Riccati blocks (StageBlocks.gathers), with
 *                  raw[n_raw - 2] = 0 and raw[n_raw - 1] = 1.
 * The problem's parameters (fixed parameters, segment lengths) are bound to ctx before a solve.
 * Each function returns 0, or nonzero when an evaluation failed (the solver treats it as a
 * failed trial point, never as a result).
 *
 * Implementations: a ctypes callback into StageBlocks (the Python reference path), and the
 * compiled stage functions called from C. */
#ifndef STARSHIP_MJ_STAGE_EVAL_H
#define STARSHIP_MJ_STAGE_EVAL_H

typedef struct ric_evaluator {
    void *ctx;
    /* f (scalar) and g at w. */
    int (*values)(void *ctx, const double *w, double *f, double *g);
    /* f, g, grad_f, jt_y and raw at w; the Hessian entries in raw are those of
     * cost + y' g (the Lagrangian with objective factor 1). */
    int (*derivatives)(void *ctx, const double *w, const double *y, double *f, double *g,
                       double *grad_f, double *jt_y, double *raw);
} ric_evaluator;

#endif
