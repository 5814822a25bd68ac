/* The cube table of calibration/subset.py: per occupied cube the sum and count of its samples and the
 * K samples of smallest priority, in an open-addressing hash table (linear probing), one pass, no GIL.
 *
 * insert(keys, prio, values, time, sums, counts, tkey, tsum, tcount, rprio, rval, rtime, limit) -> (int, int)
 *   Row i adds sums[i] and counts[i] to the cube keys[i] and offers (prio[i], values[i], time[i]) as one of
 *   its K samples (prio UINT64_MAX: no sample offered; an equal priority already kept: a duplicate, not
 *   kept twice). tkey (C,) int64 (-1: empty slot, C a power of two), tsum (C, 3), tcount (C,), rprio (C, K)
 *   uint64 (UINT64_MAX: empty), rval (C, K, 3), rtime (C, K). Stops after the row that makes more than
 *   ``limit`` cubes occupied: returns (rows consumed (all of them when it did not stop), cubes occupied).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

static int take(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t itemsize, Py_ssize_t items,
                const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->itemsize != itemsize || view->len != itemsize * items) {
        PyErr_Format(PyExc_ValueError, "_subset.insert: %s has the wrong size or type", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *insert(PyObject *self, PyObject *args)
{
    PyObject *obj[12];
    Py_ssize_t limit;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOn", &obj[0], &obj[1], &obj[2], &obj[3], &obj[4], &obj[5],
                          &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &obj[11], &limit))
        return NULL;
    Py_buffer v[12];
    Py_buffer probe;
    if (PyObject_GetBuffer(obj[0], &probe, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = probe.len / 8;
    PyBuffer_Release(&probe);
    if (PyObject_GetBuffer(obj[6], &probe, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t cap = probe.len / 8;
    PyBuffer_Release(&probe);
    if (PyObject_GetBuffer(obj[9], &probe, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t k = cap ? probe.len / 8 / cap : 0;
    PyBuffer_Release(&probe);
    if (cap < 2 || (cap & (cap - 1)) || k < 1) {
        PyErr_SetString(PyExc_ValueError, "_subset.insert: the table size must be a power of two, K >= 1");
        return NULL;
    }
    const Py_ssize_t items[12] = {n, n, 3 * n, n, 3 * n, n, cap, 3 * cap, cap, k * cap, 3 * k * cap, k * cap};
    const char *names[12] = {"keys", "prio", "values", "time", "sums", "counts", "tkey", "tsum", "tcount",
                             "rprio", "rval", "rtime"};
    int got = 0;
    for (; got < 12; got++)
        if (take(obj[got], &v[got], got >= 6, 8, items[got], names[got]) < 0) break;
    if (got < 12) {
        for (int j = 0; j < got; j++) PyBuffer_Release(&v[j]);
        return NULL;
    }
    const int64_t *keys = v[0].buf;
    const uint64_t *prio = v[1].buf;
    const double *values = v[2].buf, *time = v[3].buf, *sums = v[4].buf, *counts = v[5].buf;
    int64_t *tkey = v[6].buf;
    double *tsum = v[7].buf, *tcount = v[8].buf, *rval = v[10].buf, *rtime = v[11].buf;
    uint64_t *rprio = v[9].buf;
    Py_ssize_t occupied = 0, i = 0;
    int shift = 64;
    for (Py_ssize_t c = cap; c > 1; c >>= 1) shift--;

    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t s = 0; s < cap; s++) occupied += tkey[s] >= 0;
    for (; i < n; i++) {
        uint64_t slot = ((uint64_t)keys[i] * 0x9E3779B97F4A7C15ull) >> shift;
        while (tkey[slot] >= 0 && tkey[slot] != keys[i]) slot = (slot + 1) & (uint64_t)(cap - 1);
        if (tkey[slot] < 0) {
            tkey[slot] = keys[i];
            occupied++;
        }
        tsum[3 * slot] += sums[3 * i];
        tsum[3 * slot + 1] += sums[3 * i + 1];
        tsum[3 * slot + 2] += sums[3 * i + 2];
        tcount[slot] += counts[i];
        if (prio[i] != UINT64_MAX) {
            uint64_t *p = rprio + slot * k;
            Py_ssize_t worst = 0;
            int duplicate = 0;
            for (Py_ssize_t j = 0; j < k; j++) {
                duplicate |= p[j] == prio[i];
                if (p[j] > p[worst]) worst = j;
            }
            if (!duplicate && prio[i] < p[worst]) {
                p[worst] = prio[i];
                double *out = rval + 3 * (slot * k + worst);
                out[0] = values[3 * i];
                out[1] = values[3 * i + 1];
                out[2] = values[3 * i + 2];
                rtime[slot * k + worst] = time[i];
            }
        }
        if (occupied > limit) {
            i++;
            break;
        }
    }
    Py_END_ALLOW_THREADS

    for (int j = 0; j < 12; j++) PyBuffer_Release(&v[j]);
    return Py_BuildValue("nn", i, occupied);
}

static PyMethodDef methods[] = {
    {"insert", insert, METH_VARARGS, "Add rows to the cube table (see the module source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_subset", "The cube table of calibration/subset.py.",
                                    -1, methods};

PyMODINIT_FUNC PyInit__subset(void) { return PyModule_Create(&module); }
