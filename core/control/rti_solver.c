/* ---- tiltscan: one real-time iteration (Gauss-Newton SQP step) of a multiple-shooting OCP,
   solved by HPIPM. Stage k has x_k (nx) and u_k (nu); x_0 is not a QP variable (it is the
   measured state and enters through b_0), so stage 0 has no state and no state cost:
       min  sum_{k=1..N} 0.5 x_k' Q_k x_k + q_k' x_k  +  sum_{k=0..N-1} 0.5 u_k' R_k u_k + r_k' u_k
       s.t. x_{k+1} = A_k x_k + B_k u_k + b_k,  lbu <= u_k <= ubu,  lg <= D_k u_k <= ug
   with (A_k, B_k) the Jacobians of the discrete model at the linearisation point and
   b_k = f(xbar_k, ubar_k) - A_k xbar_k - B_k ubar_k (absolute-variable form). ---- */
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_ocp_qp_sol.h"

#define TS_MAGIC 0x7453525449LL

typedef struct {
  long long magic;
  int N, nx, nu, ng;
  struct d_ocp_qp_dim dim;
  struct d_ocp_qp qp;
  struct d_ocp_qp_sol sol;
  struct d_ocp_qp_ipm_arg arg;
  struct d_ocp_qp_ipm_ws ws;
  void *m_dim, *m_qp, *m_sol, *m_arg, *m_ws;
  int *idxbu;
  double *A, *B, *b, *xn, *zeros;
  const casadi_real **f_arg;
  casadi_real **f_res;
  casadi_int *f_iw;
  casadi_real *f_w;
} ts_rti;

static int ts_finite(const double *v, int n) {
  int i;
  for (i = 0; i < n; i++) if (!isfinite(v[i])) return 0;
  return 1;
}

CASADI_SYMBOL_EXPORT void ts_rti_free(void *p) {
  ts_rti *h = (ts_rti *)p;
  if (!h || h->magic != TS_MAGIC) return;
  h->magic = 0;
  free(h->m_dim); free(h->m_qp); free(h->m_sol); free(h->m_arg); free(h->m_ws);
  free(h->idxbu); free(h->A); free(h->B); free(h->b); free(h->xn); free(h->zeros);
  free((void *)h->f_arg); free(h->f_res); free(h->f_iw); free(h->f_w);
  free(h);
}

CASADI_SYMBOL_EXPORT void *ts_rti_create(int N, int nx, int nu, int ng, int mode, int iter_max, double tol,
                                         int warm_start) {
  ts_rti *h;
  int k, *vnx, *vnu, *vnbx, *vnbu, *vng, *vns;
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  if (N < 1 || nx < 1 || nu < 1 || ng < 0) return NULL;
  if (ts_stage_sparsity_in(0)[0] != nx || ts_stage_sparsity_in(1)[0] != nu) return NULL;
  h = (ts_rti *)calloc(1, sizeof(ts_rti));
  if (!h) return NULL;
  h->magic = TS_MAGIC; h->N = N; h->nx = nx; h->nu = nu; h->ng = ng;
  vnx = (int *)calloc(N + 1, sizeof(int)); vnu = (int *)calloc(N + 1, sizeof(int));
  vnbx = (int *)calloc(N + 1, sizeof(int)); vnbu = (int *)calloc(N + 1, sizeof(int));
  vng = (int *)calloc(N + 1, sizeof(int)); vns = (int *)calloc(N + 1, sizeof(int));
  for (k = 0; k <= N; k++) {
    vnx[k] = k == 0 ? 0 : nx;
    vnu[k] = k < N ? nu : 0;
    vnbu[k] = k < N ? nu : 0;
    vng[k] = k < N ? ng : 0;
  }
  h->m_dim = malloc(d_ocp_qp_dim_memsize(N));
  d_ocp_qp_dim_create(N, &h->dim, h->m_dim);
  d_ocp_qp_dim_set_all(vnx, vnu, vnbx, vnbu, vng, vns, &h->dim);
  free(vnx); free(vnu); free(vnbx); free(vnbu); free(vng); free(vns);
  h->m_qp = malloc(d_ocp_qp_memsize(&h->dim));
  d_ocp_qp_create(&h->dim, &h->qp, h->m_qp);
  d_ocp_qp_set_all_zero(&h->qp);
  h->m_sol = malloc(d_ocp_qp_sol_memsize(&h->dim));
  d_ocp_qp_sol_create(&h->dim, &h->sol, h->m_sol);
  h->m_arg = malloc(d_ocp_qp_ipm_arg_memsize(&h->dim));
  d_ocp_qp_ipm_arg_create(&h->dim, &h->arg, h->m_arg);
  d_ocp_qp_ipm_arg_set_default((enum hpipm_mode)mode, &h->arg);
  d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &h->arg);
  d_ocp_qp_ipm_arg_set_tol_stat(&tol, &h->arg);
  d_ocp_qp_ipm_arg_set_tol_eq(&tol, &h->arg);
  d_ocp_qp_ipm_arg_set_tol_ineq(&tol, &h->arg);
  d_ocp_qp_ipm_arg_set_tol_comp(&tol, &h->arg);
  d_ocp_qp_ipm_arg_set_warm_start(&warm_start, &h->arg);
  h->m_ws = malloc(d_ocp_qp_ipm_ws_memsize(&h->dim, &h->arg));
  d_ocp_qp_ipm_ws_create(&h->dim, &h->arg, &h->ws, h->m_ws);
  h->idxbu = (int *)calloc(nu, sizeof(int));
  for (k = 0; k < nu; k++) h->idxbu[k] = k;
  for (k = 0; k < N; k++) d_ocp_qp_set_idxbu(k, h->idxbu, &h->qp);
  h->A = (double *)calloc(nx * nx, sizeof(double));
  h->B = (double *)calloc(nx * nu, sizeof(double));
  h->b = (double *)calloc(nx, sizeof(double));
  h->xn = (double *)calloc(nx, sizeof(double));
  h->zeros = (double *)calloc(nx * (ng > 0 ? ng : 1), sizeof(double));
  ts_stage_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  h->f_arg = (const casadi_real **)calloc(sz_arg > 2 ? sz_arg : 2, sizeof(casadi_real *));
  h->f_res = (casadi_real **)calloc(sz_res > 3 ? sz_res : 3, sizeof(casadi_real *));
  h->f_iw = (casadi_int *)calloc(sz_iw > 1 ? sz_iw : 1, sizeof(casadi_int));
  h->f_w = (casadi_real *)calloc(sz_w > 1 ? sz_w : 1, sizeof(casadi_real));
  if (!h->m_dim || !h->m_qp || !h->m_sol || !h->m_arg || !h->m_ws || !h->A || !h->f_w) {
    ts_rti_free(h);
    return NULL;
  }
  return h;
}

/* Constant data, column-major blocks: Q (N+1) x nx x nx (block 0 unused), R N x nu x nu,
   lbu/ubu N x nu, D N x ng x nu, lg/ug N x ng. */
CASADI_SYMBOL_EXPORT int ts_rti_set_constant(void *p, const double *Q, const double *R, const double *lbu,
                                             const double *ubu, const double *D, const double *lg,
                                             const double *ug) {
  ts_rti *h = (ts_rti *)p;
  int k, N, nx, nu, ng;
  if (!h || h->magic != TS_MAGIC) return -3;
  N = h->N; nx = h->nx; nu = h->nu; ng = h->ng;
  for (k = 0; k <= N; k++) {
    if (k >= 1) d_ocp_qp_set_Q(k, (double *)(Q + (size_t)k * nx * nx), &h->qp);
    if (k < N) {
      d_ocp_qp_set_R(k, (double *)(R + (size_t)k * nu * nu), &h->qp);
      d_ocp_qp_set_lbu(k, (double *)(lbu + (size_t)k * nu), &h->qp);
      d_ocp_qp_set_ubu(k, (double *)(ubu + (size_t)k * nu), &h->qp);
      if (ng > 0) {
        d_ocp_qp_set_D(k, (double *)(D + (size_t)k * ng * nu), &h->qp);
        if (k >= 1) d_ocp_qp_set_C(k, h->zeros, &h->qp);
        d_ocp_qp_set_lg(k, (double *)(lg + (size_t)k * ng), &h->qp);
        d_ocp_qp_set_ug(k, (double *)(ug + (size_t)k * ng), &h->qp);
      }
    }
  }
  return 0;
}

/* One RTI step. xbar (N+1) x nx and ubar N x nu: the linearisation trajectory (xbar_0 is
   replaced by x0); q (N+1) x nx (row 0 unused), r N x nu: the cost gradients; xg, ug: primal
   guess for HPIPM's warm start (may be NULL). Out: xs (N+1) x nx with xs_0 = x0, us N x nu,
   info = [status, iterations, res_stat, res_eq, res_ineq, res_comp]. Returns the status:
   0 solved, 1..4 HPIPM's failure codes, -1 the model gave a non-finite value, -2 the solution
   is not finite, -3 bad handle. */
CASADI_SYMBOL_EXPORT int ts_rti_step(void *p, const double *xbar, const double *ubar, const double *x0,
                                     const double *q, const double *r, const double *xg, const double *ug,
                                     double *xs, double *us, double *info) {
  ts_rti *h = (ts_rti *)p;
  int N, nx, nu, k, i, j, status, iter;
  double res;
  if (!h || h->magic != TS_MAGIC) return -3;
  N = h->N; nx = h->nx; nu = h->nu;
  for (i = 0; i < 6; i++) info[i] = 0.0;
  for (k = 0; k < N; k++) {
    const double *xk = k == 0 ? x0 : xbar + (size_t)k * nx;
    const double *uk = ubar + (size_t)k * nu;
    h->f_arg[0] = xk; h->f_arg[1] = uk;
    h->f_res[0] = h->xn; h->f_res[1] = h->A; h->f_res[2] = h->B;
    if (ts_stage(h->f_arg, h->f_res, h->f_iw, h->f_w, 0) != 0 || !ts_finite(h->xn, nx) ||
        !ts_finite(h->A, nx * nx) || !ts_finite(h->B, nx * nu)) {
      info[0] = -1;
      return -1;
    }
    for (i = 0; i < nx; i++) {
      double s = h->xn[i];
      for (j = 0; j < nu; j++) s -= h->B[i + j * nx] * uk[j];
      if (k > 0) for (j = 0; j < nx; j++) s -= h->A[i + j * nx] * xk[j];
      h->b[i] = s; /* at k = 0, A_0 x0 is kept in b_0: x_1 = B_0 u_0 + b_0 */
    }
    if (k > 0) d_ocp_qp_set_A(k, h->A, &h->qp);
    d_ocp_qp_set_B(k, h->B, &h->qp);
    d_ocp_qp_set_b(k, h->b, &h->qp);
    d_ocp_qp_set_r(k, (double *)(r + (size_t)k * nu), &h->qp);
  }
  for (k = 1; k <= N; k++) d_ocp_qp_set_q(k, (double *)(q + (size_t)k * nx), &h->qp);
  if (xg && ug) {
    for (k = 0; k < N; k++) d_ocp_qp_sol_set_u(k, (double *)(ug + (size_t)k * nu), &h->sol);
    for (k = 1; k <= N; k++) d_ocp_qp_sol_set_x(k, (double *)(xg + (size_t)k * nx), &h->sol);
  }
  d_ocp_qp_ipm_solve(&h->qp, &h->sol, &h->arg, &h->ws);
  d_ocp_qp_ipm_get_status(&h->ws, &status);
  d_ocp_qp_ipm_get_iter(&h->ws, &iter);
  for (i = 0; i < nx; i++) xs[i] = x0[i];
  for (k = 1; k <= N; k++) d_ocp_qp_sol_get_x(k, &h->sol, xs + (size_t)k * nx);
  for (k = 0; k < N; k++) d_ocp_qp_sol_get_u(k, &h->sol, us + (size_t)k * nu);
  info[0] = status; info[1] = iter;
  d_ocp_qp_ipm_get_max_res_stat(&h->ws, &res); info[2] = res;
  d_ocp_qp_ipm_get_max_res_eq(&h->ws, &res); info[3] = res;
  d_ocp_qp_ipm_get_max_res_ineq(&h->ws, &res); info[4] = res;
  d_ocp_qp_ipm_get_max_res_comp(&h->ws, &res); info[5] = res;
  if (status == 0 && (!ts_finite(xs, (N + 1) * nx) || !ts_finite(us, N * nu))) status = -2;
  info[0] = status;
  return status;
}
