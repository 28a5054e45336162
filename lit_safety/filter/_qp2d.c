/* The 2-D safety QP of qp._solve_small, compiled: the same operations, in the same order, as
 * qp_small.scaled_rows and qp_small.project_active and their helpers, so that every answer,
 * status and active row is the pure-Python path's to the bit (tests/test_qp.py checks it).
 *
 * Why compiled: at 30 rows, the Python path spends about 40 us in the interpreter on about 2 us
 * of arithmetic. Python's float semantics are kept where they differ from C's defaults:
 * - math.hypot is not libm's hypot (they differ in about 1 of 1,300 last bits): `norm` below is
 *   its algorithm, a power-of-two scaling, exact squares (fma), sqrt and one correction;
 * - `x ** 2` is libm's pow, which is not always x * x at extreme magnitudes, and raises
 *   OverflowError where it overflows: `square` calls pow (built with -fno-builtin-pow) and declines;
 * - min() keeps the first of equal values; so does every scan here;
 * - no contraction of a * b + c into an fma (built with -ffp-contract=off).
 *
 * solve_2d(u_ref, A, b, lo, hi, u_out, active_out) -> int, on float64 buffers (any strides):
 * 0 optimal, 1 unconstrained, 2 infeasible (braked: the reference steering kept, full braking),
 * 3 infeasible (the caller applies its own fallback policy and active rows), and -1 declined
 * (a non-finite input or an overflow: the Python path decides, and raises where it raises).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdlib.h>

#define TOL 1e-9   /* qp_small.TOL: on a unit-norm row, in box-scaled controls */
#define FLAT 1e-12 /* a determinant this small: parallel rows, no vertex */
#define DECLINE -1

typedef struct {
    double gx, gy, h;
} Row;

/* math.hypot(x, y) of CPython, to the bit. */
static double norm(double x, double y) {
    x = fabs(x);
    y = fabs(y);
    if (isinf(x) || isinf(y)) return INFINITY;
    if (isnan(x) || isnan(y)) return NAN;
    double max = 0.0;
    if (x > max) max = x;
    if (y > max) max = y;
    if (max == 0.0) return max;
    int max_e;
    frexp(max, &max_e);
    if (max_e < -1023) { /* subnormal: ldexp(1.0, -max_e) would overflow; divide by max */
        double csum = 1.0, frac = 0.0, v[2] = {x / max, y / max};
        for (int i = 0; i < 2; i++) {
            double sq = v[i] * v[i], old = csum;
            csum += sq;
            frac += (old - csum) + sq;
        }
        return max * sqrt(csum - 1.0 + frac);
    }
    double scale = ldexp(1.0, -max_e);
    double csum = 1.0, frac1 = 0.0, frac2 = 0.0;
    double v[2] = {x * scale, y * scale}; /* lossless */
    for (int i = 0; i < 2; i++) {
        double hi = v[i] * v[i], lo = fma(v[i], v[i], -hi); /* the exact square */
        double sum = csum + hi, err = hi - (sum - csum);       /* the exact sum */
        csum = sum;
        frac1 += lo;
        frac2 += err;
    }
    double h = sqrt(csum - 1.0 + (frac1 + frac2));
    double hi = -h * h, lo = fma(-h, h, -hi);
    double sum = csum + hi, err = hi - (sum - csum);
    csum = sum;
    frac1 += lo;
    frac2 += err;
    double rest = csum - 1.0 + (frac1 + frac2);
    h += rest / (2.0 * h); /* the differential correction */
    return h / scale;
}

/* Python's d ** 2; sets *overflow where Python would raise OverflowError. */
static double square(double d, int *overflow) {
    double s = pow(fabs(d), 2.0);
    if (isinf(s) && isfinite(d)) *overflow = 1;
    return s;
}

static double value(const Row *q, double x, double y) { return q->gx * x + q->gy * y + q->h; }

static int holds(const Row *rows, int n, double x, double y) {
    for (int i = 0; i < n; i++) {
        if (value(&rows[i], x, y) < -TOL) return 0;
    }
    return 1;
}

/* The best candidate so far: the cheapest feasible one, in the order they were considered. */
typedef struct {
    double x, y, c;
    int found;
} Best;

static double distance2(double x, double y, double vx, double vy, int *overflow) {
    return square(x - vx, overflow) + square(y - vy, overflow);
}

/* A candidate (x, y) of cost c, kept if cheaper than the best and feasible for rows[:n]. */
static void consider(const Row *rows, int n, double x, double y, double c, Best *best) {
    if (c < best->c && holds(rows, n, x, y)) *best = (Best){x, y, c, 1};
}

/* The vertices of p with each of others[:m], in order, as candidates feasible for rows[:n]. */
static void consider_vertices(const Row *p, const Row *others, int m, const Row *rows, int n,
                              double vx, double vy, Best *best, int *overflow) {
    for (int j = 0; j < m; j++) {
        double det = p->gx * others[j].gy - p->gy * others[j].gx;
        if (-FLAT <= det && det <= FLAT) continue; /* parallel: no vertex */
        double x = (-p->h * others[j].gy + p->gy * others[j].h) / det;
        double y = (-p->gx * others[j].h + p->h * others[j].gx) / det;
        consider(rows, n, x, y, distance2(x, y, vx, vy, overflow), best);
    }
}

/* qp_small._added: the optimum of active[:na] and row, where row is violated at the optimum of
 * the active rows alone. */
static Best added(double vx, double vy, const Row *active, int na, const Row *row, int *overflow) {
    Best best = {0.0, 0.0, INFINITY, 0};
    double r = value(row, vx, vy);
    if (r < -TOL) { /* kept without a cost test, as in Python (r * r may be inf) */
        double x = vx - r * row->gx, y = vy - r * row->gy;
        if (holds(active, na, x, y)) best = (Best){x, y, r * r, 1};
    }
    consider_vertices(row, active, na, active, na, vx, vy, &best, overflow);
    return best;
}

/* qp_small._relaxed: the exact projection onto rows[:n] alone. */
static Best relaxed(double vx, double vy, const Row *rows, int n, int *overflow) {
    Best best = {0.0, 0.0, INFINITY, 0};
    for (int i = 0; i < n; i++) {
        const Row *p = &rows[i];
        double r = value(p, vx, vy);
        if (r < -TOL) {
            double x = vx - r * p->gx, y = vy - r * p->gy;
            consider(rows, n, x, y, distance2(x, y, vx, vy, overflow), &best);
        }
        consider_vertices(p, rows + i + 1, n - i - 1, rows, n, vx, vy, &best, overflow);
    }
    return best;
}

/* qp_small.project_rows: found with (x, y); unconstrained where v_ref violates no row. */
static Best enumerate(double vx, double vy, const Row *rows, int n, int *unconstrained,
                      int *overflow) {
    Best best = {0.0, 0.0, INFINITY, 0};
    *unconstrained = 1;
    for (int i = 0; i < n; i++) {
        const Row *p = &rows[i];
        double ri = value(p, vx, vy);
        if (!(ri < -TOL)) continue;
        *unconstrained = 0;
        consider(rows, n, vx - ri * p->gx, vy - ri * p->gy, ri * ri, &best);
        consider_vertices(p, rows, n, rows, n, vx, vy, &best, overflow);
    }
    return best;
}

/* What project_active found; r holds each row's value at the answer after the first two. */
enum Found { UNCONSTRAINED, SCANNED, ENUMERATED, ENUMERATED_UNCONSTRAINED, INFEASIBLE };

/* qp_small.project_active: (x, y) where it finds an answer. */
static enum Found project_active(double vx, double vy, const Row *rows, int n, double *r, Row *active,
                          double *px, double *py, int *overflow) {
    double x = vx, y = vy;
    int na = 0;
    for (int step = 0; step < 4 * n + 4; step++) {
        int worst_i = 0;
        for (int i = 0; i < n; i++) {
            r[i] = value(&rows[i], x, y);
            if (i > 0 && r[i] < r[worst_i]) worst_i = i;
        }
        if (r[worst_i] >= -TOL) {
            *px = x;
            *py = y;
            return na ? SCANNED : UNCONSTRAINED;
        }
        const Row *row = &rows[worst_i];
        Best next = added(vx, vy, active, na, row, overflow);
        active[na] = *row;
        if (!next.found) next = relaxed(vx, vy, active, na + 1, overflow);
        if (!next.found) return INFEASIBLE;
        x = next.x;
        y = next.y;
        na++;
        int kept = 0;
        for (int i = 0; i < na; i++) {
            if (value(&active[i], x, y) <= TOL) active[kept++] = active[i];
        }
        na = kept;
    }
    int unconstrained;
    Best last = enumerate(vx, vy, rows, n, &unconstrained, overflow);
    *px = last.x;
    *py = last.y;
    return unconstrained ? ENUMERATED_UNCONSTRAINED : last.found ? ENUMERATED : INFEASIBLE;
}

/* A strided 1-D view of a float64 or bool buffer. */
typedef struct {
    Py_buffer view;
    Py_ssize_t n, stride;
} Vec;

static int open_vec(PyObject *obj, Vec *v, const char *format, int writable) {
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &v->view, flags) < 0) return -1;
    const char *f = v->view.format;
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') f++;
    if (f[0] != format[0] || f[1] != '\0' || v->view.itemsize != (format[0] == 'd' ? 8 : 1)) {
        PyErr_Format(PyExc_TypeError, "solve_2d wants %s buffers, got format %s",
                     format[0] == 'd' ? "float64" : "bool", v->view.format);
        PyBuffer_Release(&v->view);
        return -1;
    }
    v->n = 1;
    for (int i = 0; i < v->view.ndim; i++) v->n *= v->view.shape[i];
    /* a 2-D buffer is read row-major; its last axis must be the 2 controls */
    v->stride = v->view.ndim ? v->view.strides[v->view.ndim - 1] : v->view.itemsize;
    return 0;
}

static double at(const Vec *v, Py_ssize_t i) {
    const char *base = v->view.buf;
    if (v->view.ndim == 2) {
        Py_ssize_t cols = v->view.shape[1];
        return *(const double *)(base + (i / cols) * v->view.strides[0] + (i % cols) * v->stride);
    }
    return *(const double *)(base + i * v->stride);
}

/* The rows and the answer of qp._solve_small, in scalars. Returns the status code. */
static int solve(const double *u, const double *A, const double *b, int k, const double *lo,
                 const double *hi, double *out, char *active_out, Row *rows, double *r,
                 Row *active) {
    for (int i = 0; i < 2; i++) {
        if (!isfinite(u[i]) || !isfinite(lo[i]) || !isfinite(hi[i])) return DECLINE;
    }
    for (int i = 0; i < k; i++) {
        if (!isfinite(A[2 * i]) || !isfinite(A[2 * i + 1]) || !isfinite(b[i])) return DECLINE;
    }
    double cx = (lo[0] + hi[0]) / 2, cy = (lo[1] + hi[1]) / 2;
    double s = (hi[0] - lo[0]) / 2;
    if ((hi[1] - lo[1]) / 2 > s) s = (hi[1] - lo[1]) / 2;
    if (DBL_MIN > s) s = DBL_MIN; /* qp_small.TINY */
    int n = 0, void_row = 0;
    for (int i = 0; i < k; i++) {
        double ax = A[2 * i], ay = A[2 * i + 1], nrm = norm(ax, ay);
        if (nrm != 0.0) {
            rows[n++] = (Row){ax / nrm, ay / nrm, (ax * cx + ay * cy + b[i]) / s / nrm};
        } else if (b[i] < 0) {
            void_row = 1;
        }
    }
    int zero_rows = n < k;
    rows[n++] = (Row){1.0, 0.0, (cx - lo[0]) / s};
    rows[n++] = (Row){0.0, 1.0, (cy - lo[1]) / s};
    rows[n++] = (Row){-1.0, 0.0, (hi[0] - cx) / s};
    rows[n++] = (Row){0.0, -1.0, (hi[1] - cy) / s};
    double vx = (u[0] - cx) / s, vy = (u[1] - cy) / s, x = 0.0, y = 0.0;
    int overflow = 0;
    enum Found found = INFEASIBLE;
    if (!void_row) found = project_active(vx, vy, rows, n, r, active, &x, &y, &overflow);
    if (overflow) return DECLINE;
    int status;
    if (found == UNCONSTRAINED || found == ENUMERATED_UNCONSTRAINED) {
        out[0] = u[0];
        out[1] = u[1];
        status = 1;
    } else if (found == INFEASIBLE) {
        out[0] = lo[0];
        double steer = lo[1] > u[1] ? lo[1] : u[1]; /* min(max(u1, lo1), hi1) */
        out[1] = hi[1] < steer ? hi[1] : steer;
        status = 2;
    } else {
        out[0] = cx + s * x;
        out[1] = cy + s * y;
        status = 0;
    }
    double big = fabs(out[0]);
    if (fabs(out[1]) > big) big = fabs(out[1]);
    if ((found == UNCONSTRAINED || found == SCANNED) && !zero_rows) {
        /* a·u + b = |a| s (g·v + h): active_rows' test on the values of the last scan */
        double bound = 1e-6 * (1.0 + big) / s;
        for (int i = 0; i < k; i++) active_out[i] = fabs(r[i]) <= bound;
    } else { /* qp.scalar_active_rows */
        big = 1.0 + big;
        for (int i = 0; i < k; i++) {
            double ax = A[2 * i], ay = A[2 * i + 1];
            active_out[i] = fabs(ax * out[0] + ay * out[1] + b[i]) <= 1e-6 * norm(ax, ay) * big;
        }
    }
    return status;
}

/* The rows and scratch space of one call: on the stack for the filter's sizes, else the heap. */
#define STACK_ROWS 64

static PyObject *solve_2d(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "solve_2d(u_ref, A, b, lo, hi, u_out, active_out)");
        return NULL;
    }
    Vec v[7];
    int opened = 0, code = DECLINE;
    for (; opened < 7; opened++) {
        if (open_vec(args[opened], &v[opened], opened == 6 ? "?" : "d", opened >= 5) < 0) break;
    }
    if (opened < 7) goto done;
    Py_ssize_t k = v[2].n;
    if (v[0].n != 2 || v[1].n != 2 * k || v[3].n != 2 || v[4].n != 2 || v[5].n != 2 ||
        v[6].n != k || (v[1].view.ndim == 2 && v[1].view.shape[1] != 2) || k > (1 << 24)) {
        PyErr_SetString(PyExc_ValueError, "solve_2d: u_ref [2], A [k, 2], b [k], lo [2], hi [2], "
                                          "u_out [2] and active_out [k] bool");
        goto done;
    }
    for (int i = 0; i < 7; i++) {
        if (v[i].view.ndim > 2) goto done; /* declined: the Python path reads any shape */
    }
    Row stack_rows[2 * (STACK_ROWS + 4)];
    double stack_values[(STACK_ROWS + 4) + 3 * STACK_ROWS];
    char stack_active[STACK_ROWS];
    void *heap = NULL;
    Row *rows = stack_rows;
    double *r = stack_values;
    char *active_out = stack_active;
    if (k > STACK_ROWS) {
        size_t n = (size_t)k + 4;
        heap = malloc(2 * n * sizeof(Row) + (n + 3 * (size_t)k) * sizeof(double) + (size_t)k);
        if (!heap) {
            PyErr_NoMemory();
            goto done;
        }
        rows = heap;
        r = (double *)(rows + 2 * n);
        active_out = (char *)(r + n + 3 * (size_t)k);
    }
    Row *active = rows + k + 4;
    double *A = r + k + 4, *b = A + 2 * k, u[2], lo[2], hi[2], out[2];
    for (int i = 0; i < 2; i++) {
        u[i] = at(&v[0], i);
        lo[i] = at(&v[3], i);
        hi[i] = at(&v[4], i);
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        A[2 * i] = at(&v[1], 2 * i);
        A[2 * i + 1] = at(&v[1], 2 * i + 1);
        b[i] = at(&v[2], i);
    }
    code = solve(u, A, b, (int)k, lo, hi, out, active_out, rows, r, active);
    if (code >= 0) {
        for (int i = 0; i < 2; i++) *(double *)((char *)v[5].view.buf + i * v[5].stride) = out[i];
        for (Py_ssize_t i = 0; i < k; i++) {
            *((char *)v[6].view.buf + i * v[6].stride) = active_out[i];
        }
    }
    free(heap);
done:
    for (int i = 0; i < opened; i++) PyBuffer_Release(&v[i].view);
    if (PyErr_Occurred()) return NULL;
    return PyLong_FromLong(code);
}

static PyObject *hypot_2d(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "hypot(x, y)");
        return NULL;
    }
    double x = PyFloat_AsDouble(args[0]), y = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred()) return NULL;
    return PyFloat_FromDouble(norm(x, y));
}

static PyMethodDef methods[] = {
    {"solve_2d", (PyCFunction)(void (*)(void))solve_2d, METH_FASTCALL,
     "The 2-D QP of qp._solve_small: a status code, the answer in u_out and active_out."},
    {"hypot", (PyCFunction)(void (*)(void))hypot_2d, METH_FASTCALL,
     "math.hypot(x, y) as this module computes it (for the tests)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, .m_name = "_qp2d", .m_size = -1, .m_methods = methods};

PyMODINIT_FUNC PyInit__qp2d(void) { return PyModule_Create(&module); }
