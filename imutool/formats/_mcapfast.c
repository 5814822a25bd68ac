/* Fast decoding of fixed-layout CDR messages in MCAP chunks for imutool.formats.mcap (CPython buffer
 * protocol, no numpy C API).
 *
 * decode(records, offsets, channel_id, size, frame_len, vectors, scales, time, log_time, outs, at) -> None | str
 *     ``records``: the decompressed records of one chunk (any buffer). ``offsets``: a 1-D buffer of 8-byte
 *     integers (may be strided), the start of each Message record of ``channel_id`` in ``records``.
 *     Each message must have a payload of ``size`` bytes, little-endian CDR (bytes 00 01) and a frame_id
 *     of ``frame_len`` bytes (with its NUL). Writes, for message i, into row at + i of the float64
 *     buffer ``time`` the stamp sec + nanosec * 1e-9 (s), of the uint64 buffer ``log_time`` the record's
 *     log_time (ns) when that stamp is zero (else the row is left as it is), and of each (N, 3) float64 buffer outs[j] the 3 float64 at payload offset
 *     vectors[j], times scales[j] unless it is 1.0. One pass, the GIL released. Returns None, or the
 *     reason (str) why the messages do not fit: nothing is promised about the rows then (the caller
 *     falls back to the general decoder).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define MAX_VECTORS 4
#define HEADER 31   /* opcode 1, length 8, channel id 2, sequence 4, log_time 8, publish_time 8 */

static uint64_t u64(const unsigned char *p) { uint64_t v; memcpy(&v, p, 8); return v; }
static uint32_t u32(const unsigned char *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static uint16_t u16(const unsigned char *p) { uint16_t v; memcpy(&v, p, 2); return v; }

static int little_endian(void) { const uint16_t one = 1; return *(const unsigned char *)&one == 1; }

static const char *decode_loop(const unsigned char *rec, Py_ssize_t len, const char *offs, Py_ssize_t n,
                               Py_ssize_t stride, unsigned channel, uint64_t size, uint32_t frame_len,
                               const Py_ssize_t *vec, const double *scale, int nvec,
                               double *time, uint64_t *log_time, double **outs) {
    if ((uint64_t)len < HEADER + size)
        return "message index points outside the chunk";
    const uint64_t last = (uint64_t)len - HEADER - size;   /* largest valid record offset */
    for (Py_ssize_t i = 0; i < n; i++) {
        uint64_t off;
        memcpy(&off, offs + i * stride, 8);
        if (off > last)
            return "message index points outside the chunk";
        const unsigned char *r = rec + off, *p = r + HEADER;
        if (r[0] != 0x05 || u16(r + 9) != channel)
            return "message index does not point at this channel's messages";
        if (u64(r + 1) != size + 22 || u32(p + 12) != frame_len)
            return "messages of different lengths or frame_id of varying length";
        if (p[0] != 0x00 || p[1] != 0x01)
            return "not little-endian CDR";
        int32_t sec;
        memcpy(&sec, p + 4, 4);
        time[i] = (double)sec + (double)u32(p + 8) * 1e-9;
        if (time[i] == 0.0)   /* log_time is only read when every stamp is zero: untouched pages stay free */
            log_time[i] = u64(r + 15);
        for (int j = 0; j < nvec; j++) {
            double v[3];
            memcpy(v, p + vec[j], 24);
            double *o = outs[j] + 3 * i;
            if (scale[j] != 1.0) {
                o[0] = v[0] * scale[j]; o[1] = v[1] * scale[j]; o[2] = v[2] * scale[j];
            } else {
                o[0] = v[0]; o[1] = v[1]; o[2] = v[2];
            }
        }
    }
    return NULL;
}

static PyObject *decode(PyObject *self, PyObject *args) {
    PyObject *records_obj, *offsets_obj, *vectors, *scales, *time_obj, *log_obj, *outs_obj;
    unsigned int channel;
    unsigned long long size;
    unsigned long frame_len;
    Py_ssize_t at;
    if (!PyArg_ParseTuple(args, "OOIKkO!O!OOO!n", &records_obj, &offsets_obj, &channel, &size, &frame_len,
                          &PyTuple_Type, &vectors, &PyTuple_Type, &scales, &time_obj, &log_obj,
                          &PyTuple_Type, &outs_obj, &at))
        return NULL;
    int nvec = (int)PyTuple_GET_SIZE(vectors);
    if (nvec > MAX_VECTORS || PyTuple_GET_SIZE(scales) != nvec || PyTuple_GET_SIZE(outs_obj) != nvec) {
        PyErr_SetString(PyExc_ValueError, "vectors, scales and outs must have the same length (at most 4)");
        return NULL;
    }
    if (!little_endian())
        return PyUnicode_FromString("big-endian host");
    Py_ssize_t vec[MAX_VECTORS];
    double scale[MAX_VECTORS];
    for (int j = 0; j < nvec; j++) {
        vec[j] = PyLong_AsSsize_t(PyTuple_GET_ITEM(vectors, j));
        scale[j] = PyFloat_AsDouble(PyTuple_GET_ITEM(scales, j));
        if (PyErr_Occurred())
            return NULL;
        if (vec[j] < 16 || (uint64_t)vec[j] + 24 > size) {
            PyErr_SetString(PyExc_ValueError, "vector offset outside the payload");
            return NULL;
        }
    }
    Py_buffer records = {0}, offsets = {0}, time = {0}, log_time = {0}, outs[MAX_VECTORS];
    int nouts = 0;
    PyObject *result = NULL;
    const char *reason = NULL;
    if (PyObject_GetBuffer(records_obj, &records, PyBUF_SIMPLE) < 0)
        return NULL;
    if (PyObject_GetBuffer(offsets_obj, &offsets, PyBUF_STRIDED_RO) < 0)
        goto done;
    if (offsets.ndim != 1 || offsets.itemsize != 8) {
        PyErr_SetString(PyExc_ValueError, "offsets must be a 1-D buffer of 8-byte integers");
        goto done;
    }
    Py_ssize_t n = offsets.shape[0];
    if (PyObject_GetBuffer(time_obj, &time, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    if (PyObject_GetBuffer(log_obj, &log_time, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    if (at < 0 || (at + n) * 8 > time.len || (at + n) * 8 > log_time.len) {
        PyErr_SetString(PyExc_ValueError, "rows outside the output arrays");
        goto done;
    }
    double *out_ptr[MAX_VECTORS];
    for (; nouts < nvec; nouts++) {
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(outs_obj, nouts), &outs[nouts],
                               PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
            goto done;
        if ((at + n) * 24 > outs[nouts].len) {
            nouts++;
            PyErr_SetString(PyExc_ValueError, "rows outside the output arrays");
            goto done;
        }
        out_ptr[nouts] = (double *)outs[nouts].buf + 3 * at;
    }
    Py_BEGIN_ALLOW_THREADS
    reason = decode_loop(records.buf, records.len, offsets.buf, n, offsets.strides[0], channel, size,
                         (uint32_t)frame_len, vec, scale, nvec, (double *)time.buf + at,
                         (uint64_t *)log_time.buf + at, out_ptr);
    Py_END_ALLOW_THREADS
    if (reason) {
        result = PyUnicode_FromString(reason);
    } else {
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    for (int j = 0; j < nouts; j++)
        PyBuffer_Release(&outs[j]);
    if (log_time.obj) PyBuffer_Release(&log_time);
    if (time.obj) PyBuffer_Release(&time);
    if (offsets.obj) PyBuffer_Release(&offsets);
    PyBuffer_Release(&records);
    return result;
}

static PyMethodDef methods[] = {
    {"decode", decode, METH_VARARGS, "Decode fixed-layout CDR messages of one channel into output rows."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_mcapfast", NULL, -1, methods};

PyMODINIT_FUNC PyInit__mcapfast(void) { return PyModule_Create(&module); }
