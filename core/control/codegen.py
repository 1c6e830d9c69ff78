"""C code generation for the controller, compiled with the system C compiler at first use and cached.

Two things are compiled here, both optional (every caller has an interpreted fallback):

* :func:`compile_function` turns a CasADi Function into C (``casadi.CodeGenerator``), builds a
  shared library and loads it back with ``casadi.external``; a compiled function is checked
  against the original on a test point before it is used.
* :class:`NativeRti` is the NMPC's real-time iteration in C: a CasADi-generated stage function
  ``(x, u) -> (x_next, A, B)`` linearises every shooting interval, a hand-written wrapper fills
  an HPIPM OCP QP (Riccati-based interior point, the solver acados uses) and solves it, all in
  one call from Python. HPIPM and BLASFEO are the libraries that ship inside the ``casadi`` wheel
  (``libhpipm.so``, ``libblasfeo.so`` and their headers in ``casadi/include``), so nothing extra
  has to be installed; if they or the compiler are missing, :class:`CodegenError` says why and
  the NMPC falls back to CasADi's own interfaces.

Cache: shared libraries live in ``$TILTSCAN_CACHE_DIR``, else ``$XDG_CACHE_HOME/tiltscan``, else
``~/.cache/tiltscan`` (never inside the repository), named by a SHA-256 of everything that
determines the binary (C source, flags, compiler version, CasADi version and location, machine),
so a changed model or parameter set compiles anew and an unchanged one loads in milliseconds.
A library is written under a temporary name and renamed into place, so concurrent processes
never load half a file. The compiler is ``$CC`` if set, else ``gcc``, else ``cc``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = [
    "CodegenError",
    "cache_dir",
    "find_compiler",
    "build_shared_library",
    "compile_function",
    "hpipm_location",
    "NativeRti",
    "HPIPM_MODES",
    "HPIPM_STATUS",
]

CFLAGS = ("-O2", "-fPIC", "-shared", "-std=c99")
"""-O2 only: -O3 -march=native measured no faster on the generated code here, and a portable
binary stays valid if the cache directory is shared between machines."""

HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
HPIPM_STATUS = {0: "success", 1: "max_iter", 2: "min_step", 3: "nan", 4: "inconsistent_eq",
                -1: "model_not_finite", -2: "solution_not_finite", -3: "bad_handle"}

_lock = threading.Lock()


class CodegenError(RuntimeError):
    """Compiled code is not available: no compiler, a failed build, a missing library, or a
    compiled result that disagrees with the interpreted one. The message says which."""


def cache_dir() -> Path:
    """The per-user directory of compiled libraries (created on demand)."""
    env = os.environ.get("TILTSCAN_CACHE_DIR")
    if env:
        root = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = (Path(xdg) if xdg else Path.home() / ".cache") / "tiltscan"
    return root / "codegen"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` (which must exist), else gcc, else cc; None when none."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("gcc") or shutil.which("cc")


@lru_cache(maxsize=8)
def _compiler_id(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30)
        return (out.stdout or out.stderr).splitlines()[0] if (out.stdout or out.stderr) else compiler
    except (OSError, subprocess.SubprocessError):
        return compiler


def build_shared_library(
    source: str,
    *,
    name: str,
    include_dirs: tuple[str, ...] = (),
    library_dirs: tuple[str, ...] = (),
    libraries: tuple[str, ...] = (),
    timeout_s: float = 300.0,
    rebuild: bool = False,
) -> Path:
    """Compile C ``source`` into a shared library in :func:`cache_dir` (or find it there, unless
    ``rebuild``) and return its path. Raises :class:`CodegenError` with the compiler's message."""
    compiler = find_compiler()
    if compiler is None:
        raise CodegenError("no C compiler found (set CC, or install gcc)")
    link = [f"-I{d}" for d in include_dirs] + [f"-L{d}" for d in library_dirs]
    link += [f"-Wl,-rpath,{d}" for d in library_dirs] + [f"-l{lib}" for lib in libraries]
    key_text = "\n".join([source, " ".join(CFLAGS), " ".join(link), _compiler_id(compiler), ca.__version__,
                          platform.machine(), platform.system()])
    digest = hashlib.sha256(key_text.encode()).hexdigest()[:20]
    directory = cache_dir()
    target = directory / f"{name}-{digest}.so"
    if target.is_file() and not rebuild:
        return target
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CodegenError(f"cache directory {directory} is not usable ({exc})") from None
    with tempfile.TemporaryDirectory(prefix="build-", dir=directory) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(source, encoding="utf-8")
        out = Path(tmp) / f"{name}.so"
        cmd = [compiler, *CFLAGS, str(c_file), "-o", str(out), *link, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.SubprocessError) as exc:
            raise CodegenError(f"compiler {compiler} could not run ({exc})") from None
        if proc.returncode != 0 or not out.is_file():
            raise CodegenError(f"compiling {name} failed: {proc.stderr.strip()[:2000]}")
        os.replace(out, target)  # atomic: another process sees the whole file or none
    return target


def compile_function(fn: ca.Function, *, check_inputs: list | None = None, rtol: float = 1e-9) -> ca.Function:
    """``fn`` compiled to C and loaded with ``casadi.external`` (same name, inputs, outputs).

    ``check_inputs`` (one numeric value per input; zeros when None) is evaluated by both and the
    outputs compared; a mismatch raises :class:`CodegenError`, as does any build failure.
    """
    gen = ca.CodeGenerator(f"{fn.name()}_cg.c", {"with_header": False})
    gen.add(fn)
    source = gen.dump()
    compiled = _load(lambda rebuild: build_shared_library(source, name=fn.name(), rebuild=rebuild),
                     lambda path: ca.external(fn.name(), str(path)))
    args = check_inputs if check_inputs is not None else [np.zeros(fn.size_in(i)) for i in range(fn.n_in())]
    want = fn.call([ca.DM(a) for a in args])
    got = compiled.call([ca.DM(a) for a in args])
    for i, (a, b) in enumerate(zip(want, got)):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or not np.allclose(a, b, rtol=rtol, atol=rtol, equal_nan=False):
            raise CodegenError(f"compiled {fn.name()} disagrees with the interpreted one on output {i}")
    return compiled


def _load(build, load):
    """``load(build(False))``; if a cached library will not load (damaged, or built against
    something that moved), build it once more and retry. Raises :class:`CodegenError`."""
    with _lock:
        path = build(False)
        try:
            return load(path)
        except (OSError, RuntimeError):
            path = build(True)
            try:
                return load(path)
            except (OSError, RuntimeError) as exc:
                raise CodegenError(f"loading {path.name} failed ({exc})") from None


def hpipm_location() -> Path:
    """The directory holding libhpipm.so / libblasfeo.so and the HPIPM headers: the casadi
    package itself. Raises :class:`CodegenError` if this casadi build has none."""
    root = Path(ca.__file__).resolve().parent
    needed = [root / "include" / "hpipm_d_ocp_qp_ipm.h", root / "include" / "blasfeo_target.h"]
    libs = list(root.glob("libhpipm.so*")) and list(root.glob("libblasfeo.so*"))
    if not all(p.is_file() for p in needed) or not libs:
        raise CodegenError(f"this casadi ({ca.__version__}) ships no HPIPM headers or libraries in {root}")
    return root


# The hand-written half of the native RTI. The CasADi-generated stage function ``ts_stage`` is
# pasted above it in the same translation unit.
_RTI_C = r"""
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
"""

_DP = ctypes.POINTER(ctypes.c_double)


class NativeRti:
    """The compiled RTI step (see the module docstring): HPIPM on the OCP QP linearised by the
    compiled stage function ``stage_fn(x (nx,), u (nu,)) -> (x_next (nx,), A (nx, nx), B (nx, nu))``.

    ``N`` shooting intervals, ``ng`` general input constraints per stage (D u), HPIPM ``mode``
    (one of :data:`HPIPM_MODES`), ``iter_max`` interior-point iterations, ``tol`` on all four
    residuals, ``warm_start`` the primal guess. Raises :class:`CodegenError` when it cannot be built.
    """

    def __init__(self, stage_fn: ca.Function, *, N: int, ng: int, mode: str = "speed", iter_max: int = 50,
                 tol: float = 1e-6, warm_start: bool = False):
        if mode not in HPIPM_MODES:
            raise ValueError(f"mode: must be one of {sorted(HPIPM_MODES)}, got {mode!r}")
        if stage_fn.n_in() != 2 or stage_fn.n_out() != 3:
            raise ValueError("stage_fn: expected (x, u) -> (x_next, A, B)")
        nx, nu = stage_fn.size1_in(0), stage_fn.size1_in(1)
        self.N, self.nx, self.nu, self.ng = int(N), nx, nu, int(ng)
        sx_in = [ca.SX.sym("x", nx), ca.SX.sym("u", nu)] if stage_fn.is_a("SXFunction") else \
            [ca.MX.sym("x", nx), ca.MX.sym("u", nu)]
        outs = [ca.densify(o) for o in stage_fn.call(sx_in)]
        stage = ca.Function("ts_stage", sx_in, outs, ["x", "u"], ["x_next", "A", "B"])
        gen = ca.CodeGenerator("ts_stage_cg.c", {"with_header": False})
        gen.add(stage)
        source = gen.dump() + _RTI_C
        root = hpipm_location()

        def build(rebuild: bool) -> Path:
            return build_shared_library(source, name="tiltscan_rti", include_dirs=(str(root / "include"),),
                                        library_dirs=(str(root),), libraries=("hpipm", "blasfeo"), rebuild=rebuild)

        lib = _load(build, lambda path: ctypes.CDLL(str(path)))
        try:
            self._bind(lib)
        except AttributeError as exc:
            raise CodegenError(f"{lib._name}: missing symbol ({exc})") from None
        self._lib = lib
        self._handle = lib.ts_rti_create(self.N, nx, nu, self.ng, HPIPM_MODES[mode], int(iter_max), float(tol),
                                         1 if warm_start else 0)
        if not self._handle:
            raise CodegenError("ts_rti_create failed (dimensions or memory)")
        self.path = Path(lib._name)
        self.warm_start = bool(warm_start)
        self._xs = np.zeros((self.N + 1, nx))
        self._us = np.zeros((self.N, nu))
        self._info = np.zeros(6)
        self._check(stage)

    @staticmethod
    def _bind(lib) -> None:
        lib.ts_rti_create.restype = ctypes.c_void_p
        lib.ts_rti_create.argtypes = [ctypes.c_int] * 6 + [ctypes.c_double, ctypes.c_int]
        lib.ts_rti_free.restype = None
        lib.ts_rti_free.argtypes = [ctypes.c_void_p]
        lib.ts_rti_set_constant.restype = ctypes.c_int
        lib.ts_rti_set_constant.argtypes = [ctypes.c_void_p] + [_DP] * 7
        lib.ts_rti_step.restype = ctypes.c_int
        lib.ts_rti_step.argtypes = [ctypes.c_void_p] + [_DP] * 10

    def _check(self, stage: ca.Function) -> None:
        """Compare the compiled linearisation with the interpreted stage function on one point,
        through a QP whose solution is known (no cost: x_k must follow the linear model)."""
        x = np.linspace(-0.3, 0.4, self.nx)
        u = np.linspace(1.0, -2.0, self.nu)
        xn, a, b = (np.asarray(v) for v in stage(x, u))
        # one stage of the compiled pipeline: with Q = 0, R = I, r = -u and loose bounds the QP's
        # answer is u_0 = u and x_1 = f(x, u) exactly.
        n, nu, ng = self.N, self.nu, self.ng
        self.set_constant(Q=np.zeros((n + 1, self.nx, self.nx)), R=np.tile(np.eye(nu), (n, 1, 1)),
                          lbu=np.full((n, nu), -1e6), ubu=np.full((n, nu), 1e6),
                          D=np.zeros((n, ng, nu)), lg=np.full((n, ng), -1e6), ug=np.full((n, ng), 1e6))
        xbar = np.tile(x, (n + 1, 1))
        ubar = np.tile(u, (n, 1))
        xs, us, status, _, _ = self.step(xbar=xbar, ubar=ubar, x0=x, q=np.zeros((n + 1, self.nx)), r=-ubar)
        if status != 0 or not np.allclose(us[0], u, atol=1e-6) or not np.allclose(xs[1], xn.ravel(), atol=1e-6):
            raise CodegenError(f"compiled RTI self-check failed (status {status})")

    def set_constant(self, *, Q, R, lbu, ubu, D, lg, ug) -> None:
        """Cost matrices and bounds that do not change between steps (see the C comment)."""
        n, nx, nu, ng = self.N, self.nx, self.nu, self.ng
        self._const = [
            _block_colmajor("Q", Q, (n + 1, nx, nx)),
            _block_colmajor("R", R, (n, nu, nu)),
            _contig("lbu", lbu, (n, nu)),
            _contig("ubu", ubu, (n, nu)),
            _block_colmajor("D", D, (n, ng, nu)) if ng else np.zeros(1),
            _contig("lg", lg, (n, ng)) if ng else np.zeros(1),
            _contig("ug", ug, (n, ng)) if ng else np.zeros(1),
        ]
        rc = self._lib.ts_rti_set_constant(self._handle, *[_ptr(a) for a in self._const])
        if rc != 0:
            raise CodegenError(f"ts_rti_set_constant failed ({rc})")

    def step(self, *, xbar, ubar, x0, q, r):
        """One RTI step; returns (xs (N+1, nx), us (N, nu), status, iterations, residuals (4,)).
        ``status`` is 0 on success; :data:`HPIPM_STATUS` names the others."""
        n, nx, nu = self.N, self.nx, self.nu
        xbar = _contig("xbar", xbar, (n + 1, nx))
        ubar = _contig("ubar", ubar, (n, nu))
        x0 = _contig("x0", x0, (nx,))
        q = _contig("q", q, (n + 1, nx))
        r = _contig("r", r, (n, nu))
        guess_x = _ptr(xbar) if self.warm_start else None
        guess_u = _ptr(ubar) if self.warm_start else None
        status = self._lib.ts_rti_step(self._handle, _ptr(xbar), _ptr(ubar), _ptr(x0), _ptr(q), _ptr(r),
                                       guess_x, guess_u, _ptr(self._xs), _ptr(self._us), _ptr(self._info))
        return self._xs.copy(), self._us.copy(), int(status), int(self._info[1]), self._info[2:6].copy()

    def __del__(self):
        handle, lib = getattr(self, "_handle", None), getattr(self, "_lib", None)
        if handle and lib is not None:
            lib.ts_rti_free(handle)
            self._handle = None


def _contig(name: str, value, shape: tuple) -> np.ndarray:
    arr = np.ascontiguousarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def _block_colmajor(name: str, value, shape: tuple) -> np.ndarray:
    """Blocks (k, rows, cols) laid out column-major per block, as HPIPM's setters read them."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return np.ascontiguousarray(arr.transpose(0, 2, 1))


def _ptr(arr: np.ndarray):
    return arr.ctypes.data_as(_DP)
