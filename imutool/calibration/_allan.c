/* Overlapping Allan variance: the sums of squared second differences of an integrated signal.
 *
 * For the cumulative sum x (length n) of a signal and each averaging factor m, the overlapping Allan
 * variance needs S(m) = sum_{k=0}^{n-2m-1} (x[k+2m] - 2 x[k+m] + x[k])^2 (NIST SP 1065, eq. 11).
 * numpy needs three temporaries per m; this is one pass over x per m, without the GIL.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, char kind, int writable)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    const char *fmt = view->format ? view->format : "B";
    if (fmt[0] == '<' || fmt[0] == '=' || fmt[0] == '@') fmt++;
    Py_ssize_t size = kind == 'd' ? (Py_ssize_t)sizeof(double) : (Py_ssize_t)sizeof(long long);
    int ok = view->itemsize == size && (kind == 'd' ? fmt[0] == 'd' : (fmt[0] == 'q' || fmt[0] == 'l'));
    if (!ok || view->ndim != 1) {
        PyErr_Format(PyExc_ValueError, "_allan.sums: %s must be a contiguous 1-D %s buffer", name,
                     kind == 'd' ? "float64" : "int64");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static double second_difference_sum(const double *x, Py_ssize_t n, Py_ssize_t m)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;   /* four partial sums: fewer rounding steps, more ILP */
    Py_ssize_t count = n - 2 * m, k = 0;
    const double *a = x, *b = x + m, *c = x + 2 * m;
    for (; k + 4 <= count; k += 4) {
        double d0 = c[k] - 2.0 * b[k] + a[k];
        double d1 = c[k + 1] - 2.0 * b[k + 1] + a[k + 1];
        double d2 = c[k + 2] - 2.0 * b[k + 2] + a[k + 2];
        double d3 = c[k + 3] - 2.0 * b[k + 3] + a[k + 3];
        s0 += d0 * d0;
        s1 += d1 * d1;
        s2 += d2 * d2;
        s3 += d3 * d3;
    }
    for (; k < count; k++) {
        double d = c[k] - 2.0 * b[k] + a[k];
        s0 += d * d;
    }
    return (s0 + s1) + (s2 + s3);
}

PyDoc_STRVAR(sums_doc, "sums(x, m, out): out[i] = sum_k (x[k+2m_i] - 2 x[k+m_i] + x[k])^2 for each m_i.\n\n"
             "x: float64 (n,), m: int64 (K,) with 1 <= m_i and 2 m_i < n, out: float64 (K,).");

static PyObject *sums(PyObject *self, PyObject *args)
{
    PyObject *ox, *om, *oout;
    if (!PyArg_ParseTuple(args, "OOO", &ox, &om, &oout)) return NULL;
    Py_buffer bx, bm, bout;
    if (get_buffer(ox, &bx, "x", 'd', 0) < 0) return NULL;
    if (get_buffer(om, &bm, "m", 'q', 0) < 0) {
        PyBuffer_Release(&bx);
        return NULL;
    }
    if (get_buffer(oout, &bout, "out", 'd', 1) < 0) {
        PyBuffer_Release(&bx);
        PyBuffer_Release(&bm);
        return NULL;
    }
    Py_ssize_t n = bx.shape[0], count = bm.shape[0];
    const long long *m = (const long long *)bm.buf;
    int bad = bout.shape[0] != count;
    for (Py_ssize_t i = 0; i < count && !bad; i++) bad = m[i] < 1 || 2 * m[i] >= n;
    if (!bad) {
        const double *x = (const double *)bx.buf;
        double *out = (double *)bout.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < count; i++) out[i] = second_difference_sum(x, n, (Py_ssize_t)m[i]);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&bx);
    PyBuffer_Release(&bm);
    PyBuffer_Release(&bout);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "_allan.sums: need 1 <= m < len(x) / 2 and len(out) == len(m)");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"sums", sums, METH_VARARGS, sums_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_allan",
    "Overlapping Allan variance sums; see imutool.calibration.noise.", -1, methods};

PyMODINIT_FUNC PyInit__allan(void)
{
    return PyModule_Create(&module);
}
