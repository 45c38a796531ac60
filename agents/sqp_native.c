/* The testbed's own Gauss-Newton SQP for the stage-wise OCP of agents/ocp.py (solver "sqp-native").
 *
 * The loop of casadi's sqpmethod (the same convergence test, L1 merit, Armijo backtracking and multiplier
 * update), but in C around hpipm's own OCP interface: the QP's stage blocks are scattered straight from the
 * compiled Jacobian and Hessian into hpipm's arrays, so nothing is converted per call and Python is called
 * once per solve, not once per iteration (docs/speed.md has what each part costs).
 *
 * Compiled at first use with the casadi-generated functions of one OCP (agents/sqp.py), against the libhpipm
 * and libblasfeo that casadi's wheel ships. Every index map comes from Python, checked there.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

typedef long long int cint; /* casadi_int */
typedef int (*cfun)(const double **arg, double **res, cint *iw, double *w, int mem);

/* the casadi-generated functions, compiled into the same library */
int sqp_jac(const double **arg, double **res, cint *iw, double *w, int mem);
int sqp_jac_work(cint *sz_arg, cint *sz_res, cint *sz_iw, cint *sz_w);
int sqp_hess(const double **arg, double **res, cint *iw, double *w, int mem);
int sqp_hess_work(cint *sz_arg, cint *sz_res, cint *sz_iw, cint *sz_w);
int sqp_fg(const double **arg, double **res, cint *iw, double *w, int mem);
int sqp_fg_work(cint *sz_arg, cint *sz_res, cint *sz_iw, cint *sz_w);

enum { SQP_SUCCEEDED = 0, SQP_MAX_ITER = 1, SQP_SMALL_STEP = 2, SQP_STOPPED = 3, SQP_QP_FAILED = 4,
       SQP_EVAL_FAILED = 5 };

typedef struct {
    cfun f;
    const double **arg;
    double **res;
    cint *iw;
    double *w;
} work;

/* The problem's fixed data, all owned by the caller (numpy arrays that outlive the solver). */
typedef struct {
    int N, nw, ng_rows, np;
    const int *nx, *nu, *nbx, *nbu, *ng;
    const int *xo, *uo, *go, *co;      /* per stage: offset of x_k, u_k in w; of gap_k, con_k rows in g */
    const double *lbw, *ubw, *lbg, *ubg; /* NLP bounds (infinite where unbounded) */
    int nbox;                            /* boxes, per stage [bu, bx] in hpipm's order */
    const int *box_w;                    /* the variable of each box */
    const double *box_lb_mask, *box_ub_mask;
    const int *idxbx, *idxbu;            /* per stage, flat: indices within the stage's x, u */
    int ncon;                            /* stage constraint rows, per stage in order */
    const int *con_rows;
    const double *con_lb_mask, *con_ub_mask;
    int jac_nnz, hess_nnz;
    const int *jac_col, *jac_row;        /* column and row of each Jacobian nonzero */
    const int *jac_dest, *hess_dest;     /* where each nonzero goes in the block buffer, -1: nowhere */
    const double *jac_sign;
    int nblk;
    const int *A_off, *B_off, *Q_off, *S_off, *R_off, *C_off, *D_off; /* per stage, into the block buffer */
} problem;

typedef struct {
    problem pb;
    work wjac, whess, wfg;
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg;
    struct d_ocp_qp_ipm_ws ws;
    void *mem[5];
    double *blk, *gf, *g, *jac, *hess, *dw, *bgap, *lb, *ub, *lgv, *ugv, *pi, *lam_lb, *lam_ub, *lam_lg, *lam_ug;
    double *mu_g, *mu_x, *gradlag, *wc, *gc, *lam_pos, *zero, *zeros;
    double f;
    double *const_dummy;
    int *idummy;
    /* per stage pointers for hpipm */
    double **A, **B, **b, **Q, **S, **R, **q, **r, **C, **D, **lg, **ug, **lbx, **ubx, **lbu, **ubu;
    double **lbx_mask, **ubx_mask, **lbu_mask, **ubu_mask, **lg_mask, **ug_mask;
    double **u, **x, **pis, **lam_lbs, **lam_ubs, **lam_lgs, **lam_ugs, **dz;
    int **idxbxs, **idxbus, **di;
    int qp_iter_total;
    double warm_pr;    /* the IPM's warm start below this primal infeasibility (0: never) */
    int qp_in_solve;   /* the QPs of this solve so far */
    int qp_warm, qp_warm_redone; /* of this solve: warm-started QPs, and those redone cold */
    double pr, last_t; /* the primal infeasibility at this QP's point, the previous step's length */
} sqp;

static int work_new(work *wk, cfun f, int (*size)(cint *, cint *, cint *, cint *)) {
    cint sz_arg, sz_res, sz_iw, sz_w;
    if (size(&sz_arg, &sz_res, &sz_iw, &sz_w)) return 1;
    wk->f = f;
    wk->arg = calloc(sz_arg + 1, sizeof(double *));
    wk->res = calloc(sz_res + 1, sizeof(double *));
    wk->iw = calloc(sz_iw + 1, sizeof(cint));
    wk->w = calloc(sz_w + 1, sizeof(double));
    return 0;
}

static void work_free(work *wk) {
    free(wk->arg); free(wk->res); free(wk->iw); free(wk->w);
}

static double *dalloc(int n) { return calloc(n > 0 ? n : 1, sizeof(double)); }
static double **palloc(int n) { return calloc(n, sizeof(double *)); }

void sqp_free(void *handle);

void *sqp_new(const problem *pb, int mode, int qp_iter_max, double res_g, double res_b, double res_d,
              double res_m, double warm_pr) {
    sqp *s = calloc(1, sizeof(sqp));
    if (!s) return NULL;
    s->pb = *pb;
    s->warm_pr = warm_pr;
    int N = pb->N;
    if (work_new(&s->wjac, sqp_jac, sqp_jac_work) || work_new(&s->whess, sqp_hess, sqp_hess_work)
        || work_new(&s->wfg, sqp_fg, sqp_fg_work)) {
        sqp_free(s);
        return NULL;
    }
    int *ns = calloc(N + 1, sizeof(int));
    s->mem[0] = malloc(d_ocp_qp_dim_memsize(N));
    d_ocp_qp_dim_create(N, &s->dim, s->mem[0]);
#ifdef HPIPM_SPLIT_SOFT_DIMS /* the older interface (acados' hpipm): soft bounds split by kind, none used */
    d_ocp_qp_dim_set_all((int *)pb->nx, (int *)pb->nu, (int *)pb->nbx, (int *)pb->nbu, (int *)pb->ng, ns, ns, ns,
                         &s->dim);
#else
    d_ocp_qp_dim_set_all((int *)pb->nx, (int *)pb->nu, (int *)pb->nbx, (int *)pb->nbu, (int *)pb->ng, ns, &s->dim);
#endif
    free(ns);
    s->mem[1] = malloc(d_ocp_qp_memsize(&s->dim));
    d_ocp_qp_create(&s->dim, &s->qp, s->mem[1]);
    s->mem[2] = malloc(d_ocp_qp_sol_memsize(&s->dim));
    d_ocp_qp_sol_create(&s->dim, &s->sol, s->mem[2]);
    s->mem[3] = malloc(d_ocp_qp_ipm_arg_memsize(&s->dim));
    d_ocp_qp_ipm_arg_create(&s->dim, &s->arg, s->mem[3]);
    d_ocp_qp_ipm_arg_set_default((enum hpipm_mode)mode, &s->arg);
    d_ocp_qp_ipm_arg_set_iter_max(&qp_iter_max, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_stat(&res_g, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_eq(&res_b, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_ineq(&res_d, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_comp(&res_m, &s->arg);
    s->mem[4] = malloc(d_ocp_qp_ipm_ws_memsize(&s->dim, &s->arg));
    d_ocp_qp_ipm_ws_create(&s->dim, &s->arg, &s->ws, s->mem[4]);

    int nw = pb->nw, nr = pb->ng_rows, ngap = 0;
    for (int k = 0; k < N; k++) ngap += pb->nx[k + 1];
    s->blk = dalloc(pb->nblk);
    s->gf = dalloc(nw); s->g = dalloc(nr); s->jac = dalloc(pb->jac_nnz); s->hess = dalloc(pb->hess_nnz);
    s->dw = dalloc(nw); s->bgap = dalloc(ngap); s->pi = dalloc(ngap);
    s->lb = dalloc(pb->nbox); s->ub = dalloc(pb->nbox); s->lam_lb = dalloc(pb->nbox); s->lam_ub = dalloc(pb->nbox);
    s->lgv = dalloc(pb->ncon); s->ugv = dalloc(pb->ncon); s->lam_lg = dalloc(pb->ncon); s->lam_ug = dalloc(pb->ncon);
    s->mu_g = dalloc(nr); s->mu_x = dalloc(nw); s->gradlag = dalloc(nw); s->wc = dalloc(nw); s->gc = dalloc(nr);
    s->lam_pos = dalloc(nr); s->zero = dalloc(1); s->zeros = dalloc(nw);
    s->const_dummy = dalloc(1); s->idummy = calloc(1, sizeof(int));
    double ***ptrs[] = {&s->A, &s->B, &s->b, &s->Q, &s->S, &s->R, &s->q, &s->r, &s->C, &s->D, &s->lg, &s->ug,
                        &s->lbx, &s->ubx, &s->lbu, &s->ubu, &s->lbx_mask, &s->ubx_mask, &s->lbu_mask,
                        &s->ubu_mask, &s->lg_mask, &s->ug_mask, &s->u, &s->x, &s->pis, &s->lam_lbs, &s->lam_ubs,
                        &s->lam_lgs, &s->lam_ugs, &s->dz};
    for (size_t i = 0; i < sizeof(ptrs) / sizeof(ptrs[0]); i++) *ptrs[i] = palloc(N + 1);
    s->idxbxs = calloc(N + 1, sizeof(int *)); s->idxbus = calloc(N + 1, sizeof(int *));
    s->di = calloc(N + 1, sizeof(int *));
    int box = 0, con = 0, gap = 0, ibx = 0, ibu = 0;
    for (int k = 0; k <= N; k++) {
        int last = k == N;
        s->A[k] = last ? s->const_dummy : s->blk + pb->A_off[k];
        s->B[k] = last ? s->const_dummy : s->blk + pb->B_off[k];
        s->b[k] = last ? s->const_dummy : s->bgap + gap;
        s->pis[k] = last ? s->const_dummy : s->pi + gap;
        s->Q[k] = s->blk + pb->Q_off[k]; s->S[k] = s->blk + pb->S_off[k]; s->R[k] = s->blk + pb->R_off[k];
        s->C[k] = s->blk + pb->C_off[k]; s->D[k] = s->blk + pb->D_off[k];
        s->q[k] = s->gf + pb->xo[k]; s->r[k] = s->gf + pb->uo[k];
        s->u[k] = s->dw + pb->uo[k]; s->x[k] = s->dw + pb->xo[k];
        s->lg[k] = s->lgv + con; s->ug[k] = s->ugv + con; s->lam_lgs[k] = s->lam_lg + con; s->lam_ugs[k] = s->lam_ug + con;
        s->lg_mask[k] = (double *)pb->con_lb_mask + con; s->ug_mask[k] = (double *)pb->con_ub_mask + con;
        s->lbu[k] = s->lb + box; s->ubu[k] = s->ub + box; s->lam_lbs[k] = s->lam_lb + box; s->lam_ubs[k] = s->lam_ub + box;
        s->lbu_mask[k] = (double *)pb->box_lb_mask + box; s->ubu_mask[k] = (double *)pb->box_ub_mask + box;
        s->lbx[k] = s->lb + box + pb->nbu[k]; s->ubx[k] = s->ub + box + pb->nbu[k];
        s->lbx_mask[k] = (double *)pb->box_lb_mask + box + pb->nbu[k];
        s->ubx_mask[k] = (double *)pb->box_ub_mask + box + pb->nbu[k];
        s->idxbxs[k] = (int *)pb->idxbx + ibx; s->idxbus[k] = (int *)pb->idxbu + ibu;
        s->dz[k] = s->const_dummy; s->di[k] = s->idummy;
        box += pb->nbu[k] + pb->nbx[k]; con += pb->ng[k]; ibx += pb->nbx[k]; ibu += pb->nbu[k];
        if (!last) gap += pb->nx[k + 1];
    }
    return s;
}

void sqp_free(void *handle) {
    sqp *s = handle;
    if (!s) return;
    work_free(&s->wjac); work_free(&s->whess); work_free(&s->wfg);
    for (int i = 0; i < 5; i++) free(s->mem[i]);
    double *bufs[] = {s->blk, s->gf, s->g, s->jac, s->hess, s->dw, s->bgap, s->pi, s->lb, s->ub, s->lam_lb,
                      s->lam_ub, s->lgv, s->ugv, s->lam_lg, s->lam_ug, s->mu_g, s->mu_x, s->gradlag, s->wc, s->gc,
                      s->lam_pos, s->zero, s->zeros, s->const_dummy};
    for (size_t i = 0; i < sizeof(bufs) / sizeof(bufs[0]); i++) free(bufs[i]);
    double **pp[] = {s->A, s->B, s->b, s->Q, s->S, s->R, s->q, s->r, s->C, s->D, s->lg, s->ug, s->lbx, s->ubx,
                     s->lbu, s->ubu, s->lbx_mask, s->ubx_mask, s->lbu_mask, s->ubu_mask, s->lg_mask, s->ug_mask,
                     s->u, s->x, s->pis, s->lam_lbs, s->lam_ubs, s->lam_lgs, s->lam_ugs, s->dz};
    for (size_t i = 0; i < sizeof(pp) / sizeof(pp[0]); i++) free(pp[i]);
    free(s->idxbxs); free(s->idxbus); free(s->di); free(s->idummy);
    free(s);
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts); /* time.perf_counter()'s clock on Linux */
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int all_finite(const double *v, int n) {
    for (int i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* f, grad f, g, jac g at w (the compiled Jacobian), then the Gauss-Newton Hessian with lam_g; 1 if any of them
 * failed or is not finite (a NaN parameter: fmax would pass over it and the test below would see convergence). */
static int eval_qp_data(sqp *s, const double *w, const double *p, const double *lam_g) {
    const problem *pb = &s->pb;
    work *j = &s->wjac;
    j->arg[0] = w; j->arg[1] = p;
    j->res[0] = &s->f; j->res[1] = s->gf; j->res[2] = s->g; j->res[3] = s->jac;
    if (j->f(j->arg, j->res, j->iw, j->w, 0)) return 1;
    work *h = &s->whess;
    double one = 1.0;
    h->arg[0] = w; h->arg[1] = p; h->arg[2] = &one; h->arg[3] = lam_g;
    h->res[0] = s->hess;
    if (h->f(h->arg, h->res, h->iw, h->w, 0)) return 1;
    if (!isfinite(s->f) || !all_finite(s->gf, pb->nw) || !all_finite(s->g, pb->ng_rows)
        || !all_finite(s->jac, pb->jac_nnz) || !all_finite(s->hess, pb->hess_nnz) || !all_finite(lam_g, pb->ng_rows))
        return 1;
    for (int i = 0; i < pb->jac_nnz; i++)
        if (pb->jac_dest[i] >= 0) s->blk[pb->jac_dest[i]] = pb->jac_sign[i] * s->jac[i];
    for (int i = 0; i < pb->hess_nnz; i++)
        if (pb->hess_dest[i] >= 0) s->blk[pb->hess_dest[i]] = s->hess[i];
    return 0;
}

static int eval_fg(sqp *s, const double *w, const double *p, double *f, double *g) {
    work *e = &s->wfg;
    e->arg[0] = w; e->arg[1] = p;
    e->res[0] = f; e->res[1] = g;
    return e->f(e->arg, e->res, e->iw, e->w, 0);
}

static double viol_max(const problem *pb, const double *w, const double *g) {
    double v = 0;
    for (int i = 0; i < pb->nw; i++) v = fmax(v, fmax(pb->lbw[i] - w[i], w[i] - pb->ubw[i]));
    for (int i = 0; i < pb->ng_rows; i++) v = fmax(v, fmax(pb->lbg[i] - g[i], g[i] - pb->ubg[i]));
    return v;
}

static double viol_l1(const problem *pb, const double *w, const double *g) {
    double v = 0;
    for (int i = 0; i < pb->nw; i++) v += fmax(0, pb->lbw[i] - w[i]) + fmax(0, w[i] - pb->ubw[i]);
    for (int i = 0; i < pb->ng_rows; i++) v += fmax(0, pb->lbg[i] - g[i]) + fmax(0, g[i] - pb->ubg[i]);
    return v;
}

static double finite_or_zero(double v) { return isfinite(v) ? v : 0.0; }

/* hpipm's IPM on the QP set up in s (warm_start: 0 cold, 2 from s->sol); its status, its iterations counted. */
static int ipm_solve(sqp *s, int warm_start) {
    int status, iter;
    d_ocp_qp_ipm_arg_set_warm_start(&warm_start, &s->arg);
    d_ocp_qp_ipm_solve(&s->qp, &s->sol, &s->arg, &s->ws);
    d_ocp_qp_ipm_get_status(&s->ws, &status);
    d_ocp_qp_ipm_get_iter(&s->ws, &iter);
    s->qp_iter_total += iter;
    return status;
}

/* One QP at the current point: returns hpipm's status; dw, mu_g, mu_x hold its step and multipliers. */
static int solve_qp(sqp *s, const double *w) {
    const problem *pb = &s->pb;
    int N = pb->N, gap = 0;
    for (int k = 0; k < N; k++) {
        for (int i = 0; i < pb->nx[k + 1]; i++) s->bgap[gap + i] = -s->g[pb->go[k] + i]; /* x+ = A x + B u - gap */
        gap += pb->nx[k + 1];
    }
    for (int i = 0; i < pb->nbox; i++) {
        int v = pb->box_w[i];
        s->lb[i] = finite_or_zero(pb->lbw[v]) - w[v];
        s->ub[i] = finite_or_zero(pb->ubw[v]) - w[v];
    }
    for (int i = 0; i < pb->ncon; i++) {
        int r = pb->con_rows[i];
        s->lgv[i] = finite_or_zero(pb->lbg[r]) - s->g[r];
        s->ugv[i] = finite_or_zero(pb->ubg[r]) - s->g[r];
    }
#ifdef HPIPM_SPLIT_SOFT_DIMS /* no idxs_rev */
    d_ocp_qp_set_all(s->A, s->B, s->b, s->Q, s->S, s->R, s->q, s->r, s->idxbxs, s->lbx, s->ubx, s->idxbus, s->lbu,
                     s->ubu, s->C, s->D, s->lg, s->ug, s->dz, s->dz, s->dz, s->dz, s->di, s->dz, s->dz, &s->qp);
#else
    d_ocp_qp_set_all(s->A, s->B, s->b, s->Q, s->S, s->R, s->q, s->r, s->idxbxs, s->lbx, s->ubx, s->idxbus, s->lbu,
                     s->ubu, s->C, s->D, s->lg, s->ug, s->dz, s->dz, s->dz, s->dz, s->di, s->di, s->dz, s->dz,
                     &s->qp);
#endif
    for (int k = 0; k <= N; k++) { /* the infinite sides of the boxes and rows do not count */
        if (pb->nbx[k]) { d_ocp_qp_set_lbx_mask(k, s->lbx_mask[k], &s->qp); d_ocp_qp_set_ubx_mask(k, s->ubx_mask[k], &s->qp); }
        if (pb->nbu[k]) { d_ocp_qp_set_lbu_mask(k, s->lbu_mask[k], &s->qp); d_ocp_qp_set_ubu_mask(k, s->ubu_mask[k], &s->qp); }
        if (pb->ng[k]) { d_ocp_qp_set_lg_mask(k, s->lg_mask[k], &s->qp); d_ocp_qp_set_ug_mask(k, s->ug_mask[k], &s->qp); }
    }
    /* Near convergence (a full previous step, a small gap) a QP of the same solve differs little from the one
     * before: the IPM starts from its multipliers and slacks (hpipm's warm start 2) and a zero step, and takes
     * fewer iterations (docs/speed.md). Far from it (a cold start's first iterations) such a start misleads the
     * IPM, so it starts cold there; and a warm-started QP that does not converge is solved again cold. */
    int warm = s->qp_in_solve > 0 && s->last_t == 1.0 && s->pr < s->warm_pr, status = -1;
    s->qp_in_solve++;
    if (warm) {
        for (int k = 0; k <= N; k++) {
            if (pb->nu[k]) d_ocp_qp_sol_set_u(k, s->zeros, &s->sol);
            d_ocp_qp_sol_set_x(k, s->zeros, &s->sol);
        }
        status = ipm_solve(s, 2);
        s->qp_warm++;
        s->qp_warm_redone += status != 0;
    }
    if (status != 0) status = ipm_solve(s, 0);
    d_ocp_qp_sol_get_all(&s->sol, s->u, s->x, s->dz, s->dz, s->pis, s->lam_lbs, s->lam_ubs, s->lam_lgs, s->lam_ugs,
                         s->dz, s->dz);
    /* casadi's sign convention: lambda > 0 where an upper bound is active; hpipm's pi is minus the gap's */
    gap = 0;
    for (int k = 0; k < N; k++) {
        for (int i = 0; i < pb->nx[k + 1]; i++) s->mu_g[pb->go[k] + i] = -s->pi[gap + i];
        gap += pb->nx[k + 1];
    }
    for (int i = 0; i < pb->ncon; i++) s->mu_g[pb->con_rows[i]] = s->lam_ug[i] - s->lam_lg[i];
    memset(s->mu_x, 0, pb->nw * sizeof(double));
    for (int i = 0; i < pb->nbox; i++) s->mu_x[pb->box_w[i]] = s->lam_ub[i] - s->lam_lb[i];
    for (int i = 0; i < pb->nw; i++)
        if (!isfinite(s->dw[i])) return 3;
    return status;
}

/* Solve from w (in: the start; out: the last iterate) with multipliers lam_x, lam_g (in and out).
 * max_iter SQP iterations, ls_trials backtracking trials (0: full steps), stopping past deadline (perf_counter
 * seconds; inf: none). g_out: the constraints at the last iterate. Returns an SQP_* status; info[0] iterations,
 * info[1] QP iterations, info[2] the last QP's hpipm status, info[3] the warm-started QPs, info[4] those of them
 * solved again cold. */
int sqp_solve(void *handle, double *w, const double *p, double *lam_x, double *lam_g, int max_iter, int ls_trials,
              double tol_pr, double tol_du, double deadline, double *g_out, int *info) {
    sqp *s = handle;
    const problem *pb = &s->pb;
    int nw = pb->nw, nr = pb->ng_rows;
    double sigma = 0, dx_norm = 0;
    int status = SQP_MAX_ITER, it;
    s->qp_iter_total = s->qp_in_solve = s->qp_warm = s->qp_warm_redone = 0;
    s->last_t = 0;
    info[2] = 0;
    for (it = 0;; it++) {
        if (eval_qp_data(s, w, p, lam_g)) { status = SQP_EVAL_FAILED; break; }
        /* the convergence test of sqpmethod: primal infeasibility, and the Lagrangian's gradient */
        double pr = viol_max(pb, w, s->g);
        memcpy(s->gradlag, s->gf, nw * sizeof(double));
        for (int i = 0; i < pb->jac_nnz; i++) s->gradlag[pb->jac_col[i]] += s->jac[i] * lam_g[pb->jac_row[i]];
        double du = 0;
        for (int i = 0; i < nw; i++) du = fmax(du, fabs(s->gradlag[i] + lam_x[i]));
        /* sqpmethod's order: its iteration callback (the budget), convergence, the limit, a vanishing step */
        if (now() >= deadline) { status = SQP_STOPPED; break; }
        if (pr < tol_pr && du < tol_du) { status = SQP_SUCCEEDED; break; }
        if (it >= max_iter) { status = SQP_MAX_ITER; break; }
        if (it >= 1 && dx_norm <= 1e-10) { status = SQP_SMALL_STEP; break; } /* min_step_size */
        s->pr = pr;
        int qp = solve_qp(s, w);
        info[2] = qp;
        /* 1: hpipm's iteration limit, 2: its minimum step length; either leaves a usable, inexact step, which the
         * line search and the convergence test judge (3: NaN) */
        if (qp != 0 && qp != 1 && qp != 2) { status = SQP_QP_FAILED; break; }
        double t = 1.0;
        if (ls_trials > 0) { /* sqpmethod's: L1 merit, Armijo with c1 = 1e-4, backtracking by beta = 0.8 */
            for (int i = 0; i < nr; i++) sigma = fmax(sigma, 1.01 * fabs(s->mu_g[i]));
            for (int i = 0; i < nw; i++) sigma = fmax(sigma, 1.01 * fabs(s->mu_x[i]));
            double l1_infeas = viol_l1(pb, w, s->g);
            double l1 = s->f + sigma * l1_infeas;
            double sens = 0;
            for (int i = 0; i < nw; i++) sens += s->dw[i] * s->gf[i];
            double tl1 = sens - sigma * l1_infeas;
            for (int trial = 1;; trial++) {
                double fc;
                for (int i = 0; i < nw; i++) s->wc[i] = w[i] + t * s->dw[i];
                int ok = !eval_fg(s, s->wc, p, &fc, s->gc) && isfinite(fc) && all_finite(s->gc, nr);
                if (ok && fc + sigma * viol_l1(pb, s->wc, s->gc) <= l1 + t * 1e-4 * tl1) break;
                if (trial >= ls_trials) break; /* past the trials, the last one's step is taken */
                t *= 0.8;
            }
        }
        s->last_t = t;
        dx_norm = 0;
        for (int i = 0; i < nw; i++) dx_norm = fmax(dx_norm, fabs(t * s->dw[i]));
        for (int i = 0; i < nw; i++) {
            w[i] += t * s->dw[i];
            lam_x[i] += t * (s->mu_x[i] - lam_x[i]);
        }
        for (int i = 0; i < nr; i++) lam_g[i] += t * (s->mu_g[i] - lam_g[i]);
    }
    memcpy(g_out, s->g, nr * sizeof(double));
    info[0] = it;
    info[1] = s->qp_iter_total;
    info[3] = s->qp_warm;
    info[4] = s->qp_warm_redone;
    return status;
}
