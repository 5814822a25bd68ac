/* The virtual IMU's per-sample loops (imutool/multi): one pass each, without the GIL.
 *
 * resample(time, at, values, rotation, out)
 *   out[n] = R · v(time[n]): v (M, 3) sampled at ``at`` (M,) (increasing) interpolated per axis (cubic
 *   Hermite, Catmull-Rom slopes; linear next to a non-finite value) to time (N,), NaN outside
 *   [at[0], at[M-1]]; rotation (3, 3) row-major; out (N, 3).
 * correlate(a, b, out)
 *   out[k + K] = sum_n a[n + k] b[n] over 0 <= n, n + k < len, for k = -K..K (out: 2K + 1); a, b (L,).
 * moments(a, b, out) -> rows
 *   The 6 x 6 second moments of the rows [a_n, b_n] (a, b (N, 3)) less their mean, over the rows with
 *   all six finite; returns how many there are (out zero when none).
 * track(scaled, valid, offset, threshold, rate, step, out)
 *   Per pair p (P), block b (B) of the mean differences ``scaled`` (P, B, D) in units of their noise,
 *   valid (P, B) bool: out[p, b] = |scaled[p, b] - offset[p]|^2 / D (0 where not valid), judged a second
 *   (``step`` blocks) at a time against the offset of the second before; after each second the offset
 *   (P, D, updated in place) moves towards the mean u of that second's blocks that agree (valid, out <=
 *   threshold; ``used`` of them) by min(1, used * rate) of the way.
 * block_means(stack, size, out)
 *   out[s, b] = the mean of stack[s, b·size .. (b+1)·size - 1] (stack (S, N, D), out (S, N // size, D)).
 * weighted_mean(stack, inverse, keep, out)
 *   out[n] = sum_i w_i x_i[n] / sum_i w_i over the sensors i kept (keep (S, N) bool) whose row of stack
 *   (S, N, 3) is finite, w_i = inverse[i] (S,); NaN when there are none.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* A C-contiguous buffer of ``ndim`` dimensions and items of type ``kind`` ('d' float64, '?' bool);
 * dims[k] < 0 is filled in, dims[k] >= 0 must match. */
static int take(PyObject *obj, Py_buffer *view, const char *name, char kind, int ndim, Py_ssize_t *dims,
                int writable)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    const char *fmt = view->format ? view->format : "B";
    if (fmt[0] == '<' || fmt[0] == '=' || fmt[0] == '@') fmt++;
    int ok = view->ndim == ndim && fmt[0] == kind && fmt[1] == '\0' &&
             view->itemsize == (kind == 'd' ? (Py_ssize_t)sizeof(double) : 1);
    for (int k = 0; ok && k < ndim; k++) {
        if (dims[k] < 0)
            dims[k] = view->shape[k];
        else
            ok = view->shape[k] == dims[k];
    }
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "_virtual: %s must be a contiguous %d-D %s array of the right shape", name,
                     ndim, kind == 'd' ? "float64" : "bool");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void release(Py_buffer *views, int count)
{
    for (int k = 0; k < count; k++) PyBuffer_Release(&views[k]);
}

/* The index j of the interval [at[j], at[j+1]) holding x, starting from the guess j (-1: before at[0],
 * m - 1: at or after at[m-1]). */
static Py_ssize_t locate(const double *at, Py_ssize_t m, double x, Py_ssize_t j)
{
    if (x < at[0]) return -1;
    if (x >= at[m - 1]) return m - 1;
    if (j < 0 || j >= m - 1) j = 0;
    if (at[j] <= x && x < at[j + 1]) return j;
    if (j + 2 < m && at[j + 1] <= x && x < at[j + 2]) return j + 1;
    Py_ssize_t low = 0, high = m - 1;          /* at[low] <= x < at[high] */
    while (high - low > 1) {
        Py_ssize_t mid = low + (high - low) / 2;
        if (at[mid] <= x)
            low = mid;
        else
            high = mid;
    }
    return low;
}

/* Row j's slope of axis k from its neighbours (centred where both exist, with distinct times; else the
 * one-sided slope of the interval [j0, j0 + 1] being interpolated) */
static double slope(const double *at, const double *values, Py_ssize_t m, Py_ssize_t j, Py_ssize_t j0, int k)
{
    if (j > 0 && j < m - 1 && at[j + 1] > at[j - 1])
        return (values[3 * (j + 1) + k] - values[3 * (j - 1) + k]) / (at[j + 1] - at[j - 1]);
    return (values[3 * (j0 + 1) + k] - values[3 * j0 + k]) / (at[j0 + 1] - at[j0]);
}

/* s = the values at x in [at[j], at[j+1]) by the cubic Hermite polynomial through rows j and j + 1 with the
 * slopes above (Catmull-Rom: exact for quadratics; a rate's curvature between samples is kept, which linear
 * interpolation turns into an error); linear where a neighbour is not finite */
static void hermite(const double *at, const double *values, Py_ssize_t m, Py_ssize_t j, double x, double s[3])
{
    double dx = at[j + 1] - at[j], t = (x - at[j]) / dx, t2 = t * t, t3 = t2 * t;
    double h00 = 2 * t3 - 3 * t2 + 1, h10 = t3 - 2 * t2 + t, h01 = 3 * t2 - 2 * t3, h11 = t3 - t2;
    const double *a = values + 3 * j;
    for (int k = 0; k < 3; k++) {
        double m0 = slope(at, values, m, j, j, k), m1 = slope(at, values, m, j + 1, j, k);
        double cubic = h00 * a[k] + h10 * dx * m0 + h01 * a[k + 3] + h11 * dx * m1;
        s[k] = isfinite(cubic) ? cubic : (a[k + 3] - a[k]) * t + a[k];
    }
}

PyDoc_STRVAR(resample_doc, "resample(time, at, values, rotation, out): values at ``at`` interpolated to ``time`` "
             "and turned by rotation; NaN outside.");

static PyObject *resample(PyObject *self, PyObject *args)
{
    PyObject *obj[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &obj[0], &obj[1], &obj[2], &obj[3], &obj[4])) return NULL;
    Py_buffer v[5];
    Py_ssize_t dt[1] = {-1}, da[1] = {-1}, dv[2] = {-1, 3}, dr[2] = {3, 3}, dout[2] = {-1, 3};
    if (take(obj[0], &v[0], "time", 'd', 1, dt, 0) < 0) return NULL;
    if (take(obj[1], &v[1], "at", 'd', 1, da, 0) < 0) return release(v, 1), NULL;
    Py_ssize_t n = dt[0], m = da[0];
    dv[0] = m;
    dout[0] = n;
    if (take(obj[2], &v[2], "values", 'd', 2, dv, 0) < 0) return release(v, 2), NULL;
    if (take(obj[3], &v[3], "rotation", 'd', 2, dr, 0) < 0) return release(v, 3), NULL;
    if (take(obj[4], &v[4], "out", 'd', 2, dout, 1) < 0) return release(v, 4), NULL;
    const double *time = v[0].buf, *at = v[1].buf, *values = v[2].buf, *r = v[3].buf;
    double *out = v[4].buf;

    Py_BEGIN_ALLOW_THREADS
    Py_ssize_t j = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = time[i], s[3];
        double *o = out + 3 * i;
        if (m == 0 || !(x >= at[0] && x <= at[m - 1])) {       /* outside, or NaN */
            o[0] = o[1] = o[2] = NAN;
            continue;
        }
        j = locate(at, m, x, j);
        const double *a = values + 3 * j;
        if (j == m - 1 || at[j] == x) {
            s[0] = a[0], s[1] = a[1], s[2] = a[2];
        } else {
            hermite(at, values, m, j, x, s);
        }
        for (int k = 0; k < 3; k++) o[k] = r[3 * k] * s[0] + r[3 * k + 1] * s[1] + r[3 * k + 2] * s[2];
    }
    Py_END_ALLOW_THREADS
    release(v, 5);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(correlate_doc, "correlate(a, b, out): out[k + K] = sum_n a[n + k] b[n], k = -K..K.");

static PyObject *correlate(PyObject *self, PyObject *args)
{
    PyObject *obj[3];
    if (!PyArg_ParseTuple(args, "OOO", &obj[0], &obj[1], &obj[2])) return NULL;
    Py_buffer v[3];
    Py_ssize_t da[1] = {-1}, db[1] = {-1}, dout[1] = {-1};
    if (take(obj[0], &v[0], "a", 'd', 1, da, 0) < 0) return NULL;
    db[0] = da[0];
    if (take(obj[1], &v[1], "b", 'd', 1, db, 0) < 0) return release(v, 1), NULL;
    if (take(obj[2], &v[2], "out", 'd', 1, dout, 1) < 0) return release(v, 2), NULL;
    if (dout[0] % 2 == 0) {
        release(v, 3);
        PyErr_SetString(PyExc_ValueError, "_virtual.correlate: out must have an odd length 2K + 1");
        return NULL;
    }
    const double *a = v[0].buf, *b = v[1].buf;
    double *out = v[2].buf;
    Py_ssize_t len = da[0], most = dout[0] / 2;

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = -most; k <= most; k++) {
        Py_ssize_t first = k < 0 ? -k : 0, last = k > 0 ? len - k : len;     /* n in [first, last) */
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
        Py_ssize_t i = first;
        for (; i + 4 <= last; i += 4) {
            s0 += a[i + k] * b[i];
            s1 += a[i + k + 1] * b[i + 1];
            s2 += a[i + k + 2] * b[i + 2];
            s3 += a[i + k + 3] * b[i + 3];
        }
        for (; i < last; i++) s0 += a[i + k] * b[i];
        out[k + most] = (s0 + s1) + (s2 + s3);
    }
    Py_END_ALLOW_THREADS
    release(v, 3);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(moments_doc, "moments(a, b, out) -> rows: the centred 6 x 6 second moments of the finite rows "
             "[a, b].");

static PyObject *moments(PyObject *self, PyObject *args)
{
    PyObject *obj[3];
    if (!PyArg_ParseTuple(args, "OOO", &obj[0], &obj[1], &obj[2])) return NULL;
    Py_buffer v[3];
    Py_ssize_t da[2] = {-1, 3}, db[2] = {-1, 3}, dout[2] = {6, 6};
    if (take(obj[0], &v[0], "a", 'd', 2, da, 0) < 0) return NULL;
    db[0] = da[0];
    if (take(obj[1], &v[1], "b", 'd', 2, db, 0) < 0) return release(v, 1), NULL;
    if (take(obj[2], &v[2], "out", 'd', 2, dout, 1) < 0) return release(v, 2), NULL;
    const double *a = v[0].buf, *b = v[1].buf;
    double *out = v[2].buf;
    Py_ssize_t n = da[0], rows = 0;

    Py_BEGIN_ALLOW_THREADS
    double mean[6] = {0}, sum[6][6] = {{0}};
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *p = a + 3 * i, *q = b + 3 * i;
        double total = p[0] + p[1] + p[2] + q[0] + q[1] + q[2];
        if (!isfinite(total)) continue;
        rows++;
        for (int k = 0; k < 3; k++) mean[k] += p[k], mean[k + 3] += q[k];
    }
    for (int k = 0; k < 6; k++) mean[k] = rows ? mean[k] / rows : 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *p = a + 3 * i, *q = b + 3 * i;
        if (!isfinite(p[0] + p[1] + p[2] + q[0] + q[1] + q[2])) continue;
        double x[6] = {p[0] - mean[0], p[1] - mean[1], p[2] - mean[2], q[0] - mean[3], q[1] - mean[4],
                       q[2] - mean[5]};
        for (int r = 0; r < 6; r++)
            for (int c = r; c < 6; c++) sum[r][c] += x[r] * x[c];
    }
    for (int r = 0; r < 6; r++)
        for (int c = 0; c < 6; c++) out[6 * r + c] = c >= r ? sum[r][c] : sum[c][r];
    Py_END_ALLOW_THREADS
    release(v, 3);
    return PyLong_FromSsize_t(rows);
}

PyDoc_STRVAR(track_doc, "track(scaled, valid, offset, threshold, rate, step, out): chi2/dof of each pair's block "
             "means against its tracked offset (updated in place).");

static PyObject *track(PyObject *self, PyObject *args)
{
    PyObject *obj[4];
    double threshold, rate;
    Py_ssize_t step;
    if (!PyArg_ParseTuple(args, "OOOddnO", &obj[0], &obj[1], &obj[2], &threshold, &rate, &step, &obj[3]))
        return NULL;
    if (step < 1) {
        PyErr_SetString(PyExc_ValueError, "_virtual.track: step must be at least 1");
        return NULL;
    }
    Py_buffer v[4];
    Py_ssize_t ds[3] = {-1, -1, -1}, dv[2], doff[2], dout[2];
    if (take(obj[0], &v[0], "scaled", 'd', 3, ds, 0) < 0) return NULL;
    Py_ssize_t pairs = ds[0], count = ds[1], dof = ds[2];
    dv[0] = dout[0] = doff[0] = pairs, dv[1] = dout[1] = count, doff[1] = dof;
    if (take(obj[1], &v[1], "valid", '?', 2, dv, 0) < 0) return release(v, 1), NULL;
    if (take(obj[2], &v[2], "offset", 'd', 2, doff, 1) < 0) return release(v, 2), NULL;
    if (take(obj[3], &v[3], "out", 'd', 2, dout, 1) < 0) return release(v, 3), NULL;
    const double *scaled = v[0].buf;
    const unsigned char *valid = v[1].buf;
    double *offset = v[2].buf, *out = v[3].buf;
    double *mean = PyMem_RawMalloc(sizeof(double) * (dof ? dof : 1));
    if (!mean) {
        release(v, 4);
        return PyErr_NoMemory();
    }

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < pairs; p++) {
        double *off = offset + p * dof;
        for (Py_ssize_t start = 0; start < count; start += step) {
            Py_ssize_t stop = start + step < count ? start + step : count, used = 0;
            for (Py_ssize_t k = 0; k < dof; k++) mean[k] = 0.0;
            for (Py_ssize_t b = start; b < stop; b++) {
                const double *z = scaled + (p * count + b) * dof;
                double chi2 = 0.0;
                for (Py_ssize_t k = 0; k < dof; k++) chi2 += (z[k] - off[k]) * (z[k] - off[k]);
                chi2 = valid[p * count + b] ? chi2 / dof : 0.0;
                out[p * count + b] = chi2;
                if (valid[p * count + b] && chi2 <= threshold) {
                    used++;
                    for (Py_ssize_t k = 0; k < dof; k++) mean[k] += z[k];
                }
            }
            if (used) {
                double gain = used * rate < 1.0 ? used * rate : 1.0;
                for (Py_ssize_t k = 0; k < dof; k++) off[k] += gain * (mean[k] / used - off[k]);
            }
        }
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(mean);
    release(v, 4);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(weighted_mean_doc, "weighted_mean(stack, inverse, keep, out): the inverse-variance weighted mean of the "
             "sensors kept with a finite row; NaN where none.");

static PyObject *weighted_mean(PyObject *self, PyObject *args)
{
    PyObject *obj[4];
    if (!PyArg_ParseTuple(args, "OOOO", &obj[0], &obj[1], &obj[2], &obj[3])) return NULL;
    Py_buffer v[4];
    Py_ssize_t ds[3] = {-1, -1, 3}, dw[1], dk[2], dout[2];
    if (take(obj[0], &v[0], "stack", 'd', 3, ds, 0) < 0) return NULL;
    Py_ssize_t sensors = ds[0], n = ds[1];
    dw[0] = dk[0] = sensors, dk[1] = dout[0] = n, dout[1] = 3;
    if (take(obj[1], &v[1], "inverse", 'd', 1, dw, 0) < 0) return release(v, 1), NULL;
    if (take(obj[2], &v[2], "keep", '?', 2, dk, 0) < 0) return release(v, 2), NULL;
    if (take(obj[3], &v[3], "out", 'd', 2, dout, 1) < 0) return release(v, 3), NULL;
    const double *stack = v[0].buf, *inverse = v[1].buf;
    const unsigned char *keep = v[2].buf;
    double *out = v[3].buf;

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        double total = 0.0, s[3] = {0.0, 0.0, 0.0};
        for (Py_ssize_t k = 0; k < sensors; k++) {
            const double *x = stack + (k * n + i) * 3;
            if (!keep[k * n + i] || !isfinite(x[0] + x[1] + x[2])) continue;
            total += inverse[k];
            for (int c = 0; c < 3; c++) s[c] += inverse[k] * x[c];
        }
        for (int c = 0; c < 3; c++) out[3 * i + c] = total > 0 ? s[c] / total : NAN;
    }
    Py_END_ALLOW_THREADS
    release(v, 4);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(block_means_doc, "block_means(stack, size, out): means of ``size`` consecutive rows of each sensor.");

static PyObject *block_means(PyObject *self, PyObject *args)
{
    PyObject *obj[2];
    Py_ssize_t size;
    if (!PyArg_ParseTuple(args, "OnO", &obj[0], &size, &obj[1])) return NULL;
    if (size < 1) {
        PyErr_SetString(PyExc_ValueError, "_virtual.block_means: size must be at least 1");
        return NULL;
    }
    Py_buffer v[2];
    Py_ssize_t ds[3] = {-1, -1, -1}, dout[3];
    if (take(obj[0], &v[0], "stack", 'd', 3, ds, 0) < 0) return NULL;
    Py_ssize_t sensors = ds[0], n = ds[1], dim = ds[2], blocks = n / size;
    dout[0] = sensors, dout[1] = blocks, dout[2] = dim;
    if (take(obj[1], &v[1], "out", 'd', 3, dout, 1) < 0) return release(v, 1), NULL;
    const double *stack = v[0].buf;
    double *out = v[1].buf;

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < sensors; k++)
        for (Py_ssize_t b = 0; b < blocks; b++) {
            const double *x = stack + (k * n + b * size) * dim;
            double *o = out + (k * blocks + b) * dim;
            for (Py_ssize_t c = 0; c < dim; c++) o[c] = 0.0;
            for (Py_ssize_t i = 0; i < size; i++)
                for (Py_ssize_t c = 0; c < dim; c++) o[c] += x[i * dim + c];
            for (Py_ssize_t c = 0; c < dim; c++) o[c] /= size;
        }
    Py_END_ALLOW_THREADS
    release(v, 2);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"block_means", block_means, METH_VARARGS, block_means_doc},
    {"resample", resample, METH_VARARGS, resample_doc},
    {"correlate", correlate, METH_VARARGS, correlate_doc},
    {"moments", moments, METH_VARARGS, moments_doc},
    {"track", track, METH_VARARGS, track_doc},
    {"weighted_mean", weighted_mean, METH_VARARGS, weighted_mean_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_virtual",
    "The virtual IMU's per-sample loops; see imutool.multi.", -1, methods};

PyMODINIT_FUNC PyInit__virtual(void)
{
    return PyModule_Create(&module);
}
