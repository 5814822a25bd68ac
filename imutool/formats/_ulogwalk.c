/* The compiled part of imutool.formats.ulog: the walk over a ULog file's data messages.
 *
 * walk(data, pos, end, bounds, out, n) -> (pos, n)
 *     Walk the ULog message stream of ``data`` (any buffer) from byte ``pos``, each message a header
 *     (uint16 payload size, uint8 type, little-endian) and its payload, while every message is a data
 *     message ('D') for a subscribed id whose size fits: ``bounds`` is a buffer of 65536 pairs of native
 *     int32 (the fewest and the most data bytes after the uint16 message id, -1 -1: not subscribed).
 *     The offset of each such message goes to ``out`` (a writable buffer of native int64) at index n,
 *     n + 1, ... Stops at ``end`` or at the first message that is not such a data message or reaches past
 *     ``end`` (the caller reads that one). Returns where it stopped and the new count. The GIL is released.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

static PyObject *walk(PyObject *self, PyObject *args) {
    Py_buffer data, bounds, out;
    Py_ssize_t pos, end, n;
    if (!PyArg_ParseTuple(args, "y*nny*w*n", &data, &pos, &end, &bounds, &out, &n))
        return NULL;
    PyObject *result = NULL;
    if (bounds.len < (Py_ssize_t)(65536 * 2 * sizeof(int32_t))) {
        PyErr_SetString(PyExc_ValueError, "bounds must hold 65536 pairs of int32");
        goto done;
    }
    if (end > data.len) end = data.len;
    if (pos < 0 || n < 0) {
        PyErr_SetString(PyExc_ValueError, "pos and n must not be negative");
        goto done;
    }
    const unsigned char *bytes = data.buf;
    const int32_t *limits = bounds.buf;
    int64_t *offsets = out.buf;
    Py_ssize_t capacity = out.len / (Py_ssize_t)sizeof(int64_t);
    Py_BEGIN_ALLOW_THREADS
    while (pos + 5 <= end && n < capacity) {
        const unsigned char *p = bytes + pos;
        Py_ssize_t size = p[0] | (p[1] << 8);
        if (p[2] != 'D' || size < 2 || pos + 3 + size > end) break;
        unsigned id = p[3] | (p[4] << 8);
        int32_t low = limits[2 * id], high = limits[2 * id + 1];
        if (low < 0 || size - 2 < low || size - 2 > high) break;
        offsets[n++] = pos;
        pos += 3 + size;
    }
    Py_END_ALLOW_THREADS
    result = Py_BuildValue("nn", pos, n);
done:
    PyBuffer_Release(&data);
    PyBuffer_Release(&bounds);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS, "walk(data, pos, end, bounds, out, n) -> (pos, n): the data messages from pos on"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ulogwalk", NULL, -1, methods};

PyMODINIT_FUNC PyInit__ulogwalk(void) { return PyModule_Create(&module); }
