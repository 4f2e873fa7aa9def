/* The single-sample step of kbmap_torch.online.RecursiveLeastSquares (covariance form) in one
 * call: feature row, g = P w, checks, net update, pending row, write-back.
 *
 * The Python step runs ~70 numpy calls after its one pass over P; each is a few arithmetic
 * instructions on vectors of N <= 2187 entries, but pays a fixed interpreter and dispatch cost
 * with the caches cold from that pass. Here they are a few plain loops (the gain: "numpy step
 * ms" against the compiled step in docs/benchmarks.md, Online learning). The arithmetic is the
 * Python step's (kbmap_torch/online.py `_step_cov` and `_finish`, which stays the reference and
 * the fallback when this module is not built); the tests compare the two on every state they
 * reach.
 *
 * State, all float64 and C-contiguous, owned by the Python learner and viewed here (the Stepper
 * keeps the buffers acquired, so they stay alive and cannot be resized):
 *   pb   (N, N)    P_b; only its upper triangle (i <= j) is read: the Fortran-ordered lower
 *                  triangle the BLAS sees (no copy), as in kbmap_torch/_blas.py
 *   u    (R, N)    the pending rows U, P = sigma (P_b - U^T U) with r <= R rows in use
 *   net  (out, N)  the control net transposed, G^T
 *   e    (out,)    the a-priori error e = G^T w - p (written)
 *   g    (N,)      g = P w (written)
 *   w    (N,)      the feature row (written by `step`, read by `step_row`)
 *   basis (3, 3) or None: phi_k(theta) = basis[k,0] + cos(theta) basis[k,1] + sin(theta) basis[k,2],
 *                  the same for every joint (all-revolute layers), w = phi(theta_1) (x) ... (x)
 *                  phi(theta_d), joint 1 most significant.
 * BLAS: dsymv and dgemv from SciPy's scipy.linalg.cython_blas (PyCapsules passed in), the
 * library whose thread pool kbmap_torch._blas holds at torch's thread count around each call.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

typedef void (*dsymv_t)(char *, int *, double *, double *, int *, double *, int *, double *,
                        double *, int *);
typedef void (*dgemv_t)(char *, int *, int *, double *, double *, int *, double *, int *,
                        double *, double *, int *);

/* the same thresholds as online.py (_ALPHA_MAX, the definiteness tolerance) */
#define ALPHA_MAX 1e150
#define DEF_TOL 1e-12

enum { ST_OK = 0, ST_THETA = 1, ST_TARGET = 2, ST_OVERFLOW = 3, ST_DEFINITE = 4 };

typedef struct {
    PyObject_HEAD
    Py_buffer pb, u, net, e, g, w, basis;
    int have_basis;
    int n, rank, out, d;
    double lam;
    double *x; /* (R,) scratch: U w */
    dsymv_t dsymv;
    dgemv_t dgemv;
} Stepper;

static void release_all(Stepper *s)
{
    Py_buffer *bufs[] = {&s->pb, &s->u, &s->net, &s->e, &s->g, &s->w, &s->basis};
    for (size_t i = 0; i < sizeof(bufs) / sizeof(bufs[0]); i++) {
        if (bufs[i]->obj != NULL)
            PyBuffer_Release(bufs[i]);
    }
    PyMem_Free(s->x);
    s->x = NULL;
}

static void Stepper_dealloc(Stepper *s)
{
    release_all(s);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

/* A writable (or read-only) C-contiguous float64 buffer of ndim dimensions. */
static int get_f64(PyObject *obj, Py_buffer *view, int ndim, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError,
                     "_rls_kernel.Stepper: %s must be a %sC-contiguous float64 array", name,
                     writable ? "writable " : "");
        return -1;
    }
    if (view->ndim != ndim || view->itemsize != 8 || view->format == NULL ||
        strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "_rls_kernel.Stepper: %s must be a %d-d float64 array",
                     name, ndim);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void *capsule_ptr(PyObject *cap, const char *name)
{
    if (!PyCapsule_CheckExact(cap)) {
        PyErr_Format(PyExc_TypeError, "_rls_kernel.Stepper: %s must be a PyCapsule", name);
        return NULL;
    }
    return PyCapsule_GetPointer(cap, PyCapsule_GetName(cap));
}

static int Stepper_init(Stepper *s, PyObject *args, PyObject *kwds)
{
    PyObject *pb, *u, *net, *e, *g, *w, *basis, *csymv, *cgemv;
    double lam;
    static char *kwlist[] = {"pb", "u", "net", "e", "g", "w", "basis", "forgetting",
                             "dsymv", "dgemv", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOOOOOOdOO", kwlist, &pb, &u, &net, &e, &g,
                                     &w, &basis, &lam, &csymv, &cgemv))
        return -1;
    release_all(s);
    if (!(lam > 0.0 && lam <= 1.0)) {
        PyErr_SetString(PyExc_ValueError, "_rls_kernel.Stepper: forgetting must lie in (0, 1]");
        return -1;
    }
    if (get_f64(pb, &s->pb, 2, 0, "pb") < 0 || get_f64(u, &s->u, 2, 1, "u") < 0 ||
        get_f64(net, &s->net, 2, 1, "net") < 0 || get_f64(e, &s->e, 1, 1, "e") < 0 ||
        get_f64(g, &s->g, 1, 1, "g") < 0 || get_f64(w, &s->w, 1, 1, "w") < 0)
        goto fail;
    s->have_basis = basis != Py_None;
    if (s->have_basis && get_f64(basis, &s->basis, 2, 0, "basis") < 0)
        goto fail;
    Py_ssize_t n = s->pb.shape[0];
    if (s->pb.shape[1] != n || n < 1 || n > INT_MAX / 2 || s->u.shape[1] != n ||
        s->u.shape[0] < 1 || s->net.shape[1] != n || s->net.shape[0] < 1 ||
        s->e.shape[0] != s->net.shape[0] || s->g.shape[0] != n || s->w.shape[0] != n) {
        PyErr_SetString(PyExc_ValueError,
                        "_rls_kernel.Stepper: expected pb (N, N), u (R, N), net (out, N), "
                        "e (out,), g (N,), w (N,)");
        goto fail;
    }
    s->n = (int)n;
    s->rank = (int)s->u.shape[0];
    s->out = (int)s->net.shape[0];
    s->d = 0;
    if (s->have_basis) {
        if (s->basis.shape[0] != 3 || s->basis.shape[1] != 3) {
            PyErr_SetString(PyExc_ValueError, "_rls_kernel.Stepper: basis must be (3, 3)");
            goto fail;
        }
        Py_ssize_t m = 1;
        while (m < n) {
            m *= 3;
            s->d++;
        }
        if (m != n) {
            PyErr_SetString(PyExc_ValueError,
                            "_rls_kernel.Stepper: with a basis, N must be 3**n_joints");
            goto fail;
        }
    }
    s->lam = lam;
    s->dsymv = (dsymv_t)capsule_ptr(csymv, "dsymv");
    s->dgemv = (dgemv_t)capsule_ptr(cgemv, "dgemv");
    if (s->dsymv == NULL || s->dgemv == NULL)
        goto fail;
    s->x = PyMem_Malloc(sizeof(double) * (size_t)s->rank);
    if (s->x == NULL) {
        PyErr_NoMemory();
        goto fail;
    }
    return 0;
fail:
    release_all(s);
    return -1;
}

/* A 1-d float64 buffer of `len` entries, any stride (read-only). */
static int get_vec(PyObject *obj, Py_buffer *view, Py_ssize_t len, const char *name)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "_rls_kernel.step: %s must be a float64 array", name);
        return -1;
    }
    if (view->ndim != 1 || view->shape[0] != len || view->format == NULL ||
        strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "_rls_kernel.step: %s must be a (%zd,) float64 array",
                     name, len);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static double vget(const Py_buffer *v, Py_ssize_t i)
{
    return *(const double *)((const char *)v->buf + i * v->strides[0]);
}

/* The feature row w = phi(theta_1) (x) ... (x) phi(theta_d) into w, built in place from the
 * back (entry i of the first j factors becomes entries 3i, 3i+1, 3i+2), products in the order of
 * online._FeatureRow.row_np. */
static void feature_row(const Stepper *s, const Py_buffer *theta, double *w)
{
    const double *m = (const double *)s->basis.buf;
    Py_ssize_t len = 1;
    w[0] = 1.0;
    for (int j = 0; j < s->d; j++) {
        double th = vget(theta, j), c = cos(th), sn = sin(th), phi[3];
        for (int k = 0; k < 3; k++)
            phi[k] = m[3 * k] + c * m[3 * k + 1] + sn * m[3 * k + 2];
        if (j == 0) {
            w[0] = phi[0];
            w[1] = phi[1];
            w[2] = phi[2];
        } else {
            for (Py_ssize_t i = len - 1; i >= 0; i--) {
                double a = w[i];
                w[3 * i + 2] = a * phi[2];
                w[3 * i + 1] = a * phi[1];
                w[3 * i] = a * phi[0];
            }
        }
        len *= 3;
    }
}

/* The step after the feature row; see online.RecursiveLeastSquares._step_cov / _finish. */
static PyObject *step_common(Stepper *s, const Py_buffer *target, int r, double sig,
                             PyObject *param_obj)
{
    const int n = s->n, out = s->out;
    double *w = (double *)s->w.buf, *g = (double *)s->g.buf, *u = (double *)s->u.buf;
    double *net = (double *)s->net.buf, *e = (double *)s->e.buf, *x = s->x;
    const double *pb = (const double *)s->pb.buf;
    Py_buffer pv;
    int have_param = param_obj != Py_None;

    for (int o = 0; o < out; o++) {
        if (!isfinite(vget(target, o)))
            return Py_BuildValue("(iddd)", ST_TARGET, 0.0, 0.0, 0.0);
    }
    if (have_param) { /* the parameter's memory (N, out): checked before anything changes */
        if (get_f64(param_obj, &pv, 2, 1, "param") < 0)
            return NULL;
        if (pv.shape[0] != n || pv.shape[1] != out) {
            PyBuffer_Release(&pv);
            PyErr_SetString(PyExc_ValueError, "_rls_kernel.step: param must be (N, out)");
            return NULL;
        }
    }
    /* g = P_b w (upper triangle of the C array = lower of the Fortran one), then - U^T (U w) */
    {
        char uplo = 'L';
        int nn = n, one = 1;
        double a1 = 1.0, b0 = 0.0;
        s->dsymv(&uplo, &nn, &a1, (double *)pb, &nn, w, &one, &b0, g, &one);
        if (r > 0) {
            char tr = 'T', no = 'N';
            int rr = r;
            double m1 = -1.0, b1 = 1.0;
            s->dgemv(&tr, &nn, &rr, &a1, u, &nn, w, &one, &b0, x, &one);  /* x = U w */
            s->dgemv(&no, &nn, &rr, &m1, u, &nn, x, &one, &b1, g, &one);  /* g -= U^T x */
        }
    }
    double wpw = 0.0;
    for (int i = 0; i < n; i++) {
        g[i] *= sig; /* g = P w */
        wpw += w[i] * g[i];
    }
    double alpha = s->lam + wpw;
    if (!(alpha < ALPHA_MAX)) {
        if (have_param)
            PyBuffer_Release(&pv);
        return Py_BuildValue("(iddd)", ST_OVERFLOW, alpha, wpw, 0.0);
    }
    if (!(wpw >= -DEF_TOL * (s->lam + fabs(wpw)))) {
        if (have_param)
            PyBuffer_Release(&pv);
        return Py_BuildValue("(iddd)", ST_DEFINITE, alpha, wpw, 0.0);
    }
    /* e = G^T w - p; G <- G - g e^T / alpha (net is G^T, rows of N) */
    const double inv_alpha = 1.0 / alpha;
    for (int o = 0; o < out; o++) {
        double *row = net + (Py_ssize_t)o * n, acc = 0.0;
        for (int i = 0; i < n; i++)
            acc += row[i] * w[i];
        e[o] = acc - vget(target, o);
        const double c = e[o] * inv_alpha;
        for (int i = 0; i < n; i++)
            row[i] -= c * g[i];
    }
    /* the new pending row u_r = g / sqrt(alpha sigma), and |g|^2 for the trace recurrence */
    const double su = 1.0 / sqrt(alpha * sig);
    double gg = 0.0, *ur = u + (Py_ssize_t)r * n;
    for (int i = 0; i < n; i++) {
        ur[i] = g[i] * su;
        gg += g[i] * g[i];
    }
    if (have_param) { /* param (N, out) <- net^T */
        double *pp = (double *)pv.buf;
        for (int i = 0; i < n; i++)
            for (int o = 0; o < out; o++)
                pp[(Py_ssize_t)i * out + o] = net[(Py_ssize_t)o * n + i];
        PyBuffer_Release(&pv);
    }
    return Py_BuildValue("(iddd)", ST_OK, alpha, wpw, gg);
}

/* args[k], args[k + 1]: the pending count r and sigma; nargs must be `want` */
static int parse_step(Stepper *s, PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want,
                      Py_ssize_t k, const char *fname, int *r, double *sig)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "_rls_kernel.%s takes %zd arguments (%zd given)", fname,
                     want, nargs);
        return -1;
    }
    long rl = PyLong_AsLong(args[k]);
    if (rl == -1 && PyErr_Occurred())
        return -1;
    if (rl < 0 || rl >= s->rank) {
        PyErr_Format(PyExc_ValueError, "_rls_kernel.%s: pending count %ld outside [0, %d)",
                     fname, rl, s->rank);
        return -1;
    }
    *r = (int)rl;
    *sig = PyFloat_AsDouble(args[k + 1]);
    if (*sig == -1.0 && PyErr_Occurred())
        return -1;
    if (!(*sig > 0.0 && isfinite(*sig))) {
        PyErr_Format(PyExc_ValueError, "_rls_kernel.%s: sigma must be finite and > 0", fname);
        return -1;
    }
    return 0;
}

/* step(theta (d,), target (out,), r, sigma, param (N, out) or None) -> (status, alpha, wpw, gg) */
static PyObject *Stepper_step(Stepper *s, PyObject *const *args, Py_ssize_t nargs)
{
    int r;
    double sig;
    Py_buffer th, tg;
    if (!s->have_basis) {
        PyErr_SetString(PyExc_ValueError, "_rls_kernel.step: the Stepper has no basis");
        return NULL;
    }
    if (parse_step(s, args, nargs, 5, 2, "step", &r, &sig) < 0)
        return NULL;
    if (get_vec(args[0], &th, s->d, "theta") < 0)
        return NULL;
    if (get_vec(args[1], &tg, s->out, "target") < 0) {
        PyBuffer_Release(&th);
        return NULL;
    }
    PyObject *res;
    int finite = 1;
    for (int j = 0; j < s->d; j++)
        finite &= isfinite(vget(&th, j)) != 0;
    if (!finite) {
        res = Py_BuildValue("(iddd)", ST_THETA, 0.0, 0.0, 0.0);
    } else {
        feature_row(s, &th, (double *)s->w.buf);
        res = step_common(s, &tg, r, sig, args[4]);
    }
    PyBuffer_Release(&th);
    PyBuffer_Release(&tg);
    return res;
}

/* step_row(target (out,), r, sigma, param or None): the same step with the feature row
 * already written into the Stepper's w (prismatic layouts; the row is checked for finiteness) */
static PyObject *Stepper_step_row(Stepper *s, PyObject *const *args, Py_ssize_t nargs)
{
    int r;
    double sig;
    Py_buffer tg;
    if (parse_step(s, args, nargs, 4, 1, "step_row", &r, &sig) < 0)
        return NULL;
    const double *w = (const double *)s->w.buf;
    for (int i = 0; i < s->n; i++) {
        if (!isfinite(w[i]))
            return Py_BuildValue("(iddd)", ST_THETA, 0.0, 0.0, 0.0);
    }
    if (get_vec(args[0], &tg, s->out, "target") < 0)
        return NULL;
    PyObject *res = step_common(s, &tg, r, sig, args[3]);
    PyBuffer_Release(&tg);
    return res;
}

static PyMethodDef Stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Stepper_step, METH_FASTCALL,
     "step(theta, target, r, sigma, param) -> (status, alpha, wpw, gg)"},
    {"step_row", (PyCFunction)(void (*)(void))Stepper_step_row, METH_FASTCALL,
     "step_row(target, r, sigma, param) -> (status, alpha, wpw, gg)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "kbmap_torch._ext._rls_kernel.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The RLS single-sample step on a learner's buffers (see the module source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stepper_init,
    .tp_dealloc = (destructor)Stepper_dealloc,
    .tp_methods = Stepper_methods,
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_rls_kernel",
    "The compiled single-sample RLS step of kbmap_torch.online (optional; see the source).", -1,
    NULL,
};

PyMODINIT_FUNC PyInit__rls_kernel(void)
{
    if (PyType_Ready(&StepperType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL)
        return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "ST_OK", ST_OK) < 0 ||
        PyModule_AddIntConstant(m, "ST_THETA", ST_THETA) < 0 ||
        PyModule_AddIntConstant(m, "ST_TARGET", ST_TARGET) < 0 ||
        PyModule_AddIntConstant(m, "ST_OVERFLOW", ST_OVERFLOW) < 0 ||
        PyModule_AddIntConstant(m, "ST_DEFINITE", ST_DEFINITE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
