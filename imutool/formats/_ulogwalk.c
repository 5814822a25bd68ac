/* The compiled part of imutool.formats.ulog: the walk over a ULog file's messages.
 *
 * walk(data, pos, end, actions, bounds, out, n, others, m) -> (pos, n, m)
 *     Walk the ULog message stream of ``data`` (any buffer) from byte ``pos``, each message a header
 *     (uint16 payload size, uint8 type, little-endian) and its payload, while each message is one the
 *     caller lets it pass: ``actions`` is a buffer of 256 pairs of native int32 per message type (what to
 *     do, the smallest payload), what to do one of
 *       0  stop there (the caller reads the message),
 *       1  a data message: its uint16 message id must be subscribed and its size fit: ``bounds`` is a
 *          buffer of 65536 pairs of native int32 (the fewest and the most data bytes after the id; -1 -1:
 *          not subscribed); its offset goes to ``out`` (writable, native int64) at index n, n + 1, ...
 *       2  a key-value message (info, parameter: uint8 key length, key "type name", value), 3 the same
 *          after one more byte (multi info, default parameter): the key must fit, and a value of a basic
 *          type (``float``, ``int32_t``...) have its size,
 *       4  any payload of at least the smallest,
 *       5  a sync message: the 8 sync bytes,
 *     the offsets of those of 2-5 go to ``others`` (writable, native int64) at index m, m + 1, ...
 *     Stops at ``end``, at a message that reaches past it, or at one that does not pass. Returns where it
 *     stopped and the new counts. The GIL is released.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

enum { STOP, DATA, KEY_VALUE, KEY_VALUE_AFTER_BYTE, ANY, SYNC };

static const unsigned char SYNC_BYTES[8] = {0x2F, 0x73, 0x13, 0x20, 0x25, 0x0C, 0xBB, 0x12};
static const struct { const char *name; int bytes; } BASIC[] = {
    {"int8_t", 1}, {"uint8_t", 1}, {"bool", 1}, {"char", 1}, {"int16_t", 2}, {"uint16_t", 2},
    {"int32_t", 4}, {"uint32_t", 4}, {"float", 4}, {"int64_t", 8}, {"uint64_t", 8}, {"double", 8},
};

/* Whether a key-value payload's key fits and a basic-typed value has its type's size. */
static int key_value_fits(const unsigned char *payload, Py_ssize_t size, int start) {
    if (size <= start) return 0;
    Py_ssize_t key_end = start + 1 + payload[start];
    if (key_end > size) return 0;
    const unsigned char *key = payload + start + 1;
    Py_ssize_t type_len = 0;
    while (start + 1 + type_len < key_end && key[type_len] != ' ') type_len++;
    for (size_t k = 0; k < sizeof BASIC / sizeof BASIC[0]; k++) {
        if ((Py_ssize_t)strlen(BASIC[k].name) == type_len && memcmp(BASIC[k].name, key, type_len) == 0)
            return size - key_end == BASIC[k].bytes;
    }
    return 1;    /* an array or another type: any value size */
}

static PyObject *walk(PyObject *self, PyObject *args) {
    Py_buffer data, actions, bounds, out, others;
    Py_ssize_t pos, end, n, m;
    if (!PyArg_ParseTuple(args, "y*nny*y*w*nw*n", &data, &pos, &end, &actions, &bounds, &out, &n, &others, &m))
        return NULL;
    PyObject *result = NULL;
    if (actions.len < (Py_ssize_t)(256 * 2 * sizeof(int32_t)) ||
            bounds.len < (Py_ssize_t)(65536 * 2 * sizeof(int32_t))) {
        PyErr_SetString(PyExc_ValueError, "actions must hold 256 and bounds 65536 pairs of int32");
        goto done;
    }
    if (end > data.len) end = data.len;
    if (pos < 0 || n < 0 || m < 0) {
        PyErr_SetString(PyExc_ValueError, "pos, n and m must not be negative");
        goto done;
    }
    const unsigned char *bytes = data.buf;
    const int32_t *action = actions.buf, *limits = bounds.buf;
    int64_t *offsets = out.buf, *passed = others.buf;
    Py_ssize_t capacity = out.len / (Py_ssize_t)sizeof(int64_t);
    Py_ssize_t other_capacity = others.len / (Py_ssize_t)sizeof(int64_t);
    Py_BEGIN_ALLOW_THREADS
    while (pos + 3 <= end) {
        const unsigned char *p = bytes + pos, *payload = p + 3;
        Py_ssize_t size = p[0] | (p[1] << 8);
        int what = action[2 * p[2]];
        if (what == STOP || size < action[2 * p[2] + 1] || pos + 3 + size > end) break;
        if (what == DATA) {
            if (size < 2 || n >= capacity) break;
            unsigned id = payload[0] | (payload[1] << 8);
            int32_t low = limits[2 * id], high = limits[2 * id + 1];
            if (low < 0 || size - 2 < low || size - 2 > high) break;
            offsets[n++] = pos;
        } else {
            if (m >= other_capacity) break;
            if (what == KEY_VALUE || what == KEY_VALUE_AFTER_BYTE) {
                if (!key_value_fits(payload, size, what == KEY_VALUE ? 0 : 1)) break;
            } else if (what == SYNC) {
                if (size < 8 || memcmp(payload, SYNC_BYTES, 8) != 0) break;
            } else if (what != ANY) {
                break;
            }
            passed[m++] = pos;
        }
        pos += 3 + size;
    }
    Py_END_ALLOW_THREADS
    result = Py_BuildValue("nnn", pos, n, m);
done:
    PyBuffer_Release(&data);
    PyBuffer_Release(&actions);
    PyBuffer_Release(&bounds);
    PyBuffer_Release(&out);
    PyBuffer_Release(&others);
    return result;
}

static PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS, "walk(data, pos, end, actions, bounds, out, n, others, m) -> (pos, n, m): the messages from pos on"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ulogwalk", NULL, -1, methods};

PyMODINIT_FUNC PyInit__ulogwalk(void) { return PyModule_Create(&module); }
