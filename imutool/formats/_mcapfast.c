/* The compiled parts of imutool.formats.mcap's fast read (CPython buffer protocol, no numpy C API).
 *
 * scan(data) -> (chunks, entries, compressions, records, loose_messages, data_end, truncated_at, error)
 *     One walk over the top-level records of an MCAP file (``data``: any buffer, starting with the
 *     magic), exactly as mcap.scan.scan_python walks them. ``chunks``: a bytearray of CHUNK_COLUMNS native
 *     int64 per Chunk record (see the C_ names below; mcap.scan.CHUNK_ROW), ``checksum`` 1 when its records
 *     are a zstd frame whose descriptor says it carries a content checksum. ``entries``: ENTRY_COLUMNS
 *     int64 per Message Index record of the last chunk before it (mcap.scan.ENTRY_ROW: chunk number, channel,
 *     source 0, position of its (time, offset) uint64 pairs, number of whole pairs, slot -1, row 0); a
 *     later index of the same channel in the same chunk replaces the earlier one in place, so each chunk's
 *     entries are rows first..first + count - 1. ``compressions``: the distinct compression names (str,
 *     invalid UTF-8 replaced). ``records``: (opcode, position, body start, end) of each Schema, Channel
 *     and Metadata record, for the caller to read. ``data_end``: the position of the DataEnd record, or
 *     None. ``truncated_at``: the position of an incomplete last record, or None. ``error``: None, or
 *     (position, 1) for a chunk whose header runs past its record,
 *     (position, 2) for one whose records do; the walk stops there. The walk stops at the Footer. Every
 *     length is checked against the buffer before it is used.
 *
 * walk(records) -> (messages, definitions, broken)
 *     Walk the records of a decompressed chunk, as mcap.scan.walk_records does: ``messages`` a bytearray of
 *     (offset, channel id) native int64 pairs of its Message records, ``definitions`` (opcode, body start,
 *     end) of its Schema and Channel records, ``broken`` the offset of a record that runs past the end (the
 *     walk stops there) or None.
 *
 * decode_chunks(data, extra, chunks, entries, numbers, decompress, fetch, slots) -> list | (k, what, reason)
 *     Decode the messages of the chunks ``numbers`` (an int64 buffer of chunk numbers) into their rows.
 *     A chunk whose checksum column is 1 is decompressed by ``decompress(memoryview, uncompressed size)``
 *     with the GIL held (python-zstandard releases it while it decompresses and verifies the checksum),
 *     any other one by ``fetch(k)``, which returns its verified records. Then every entry of the chunk
 *     with slot >= 0 and count > 0 is decoded, the GIL released: the offsets are the second uint64 of
 *     each pair at ``at`` in ``data`` (source 0) or ``extra`` (source 1); message i goes to row row + i
 *     of slots[slot] = (channel id, layout, time, log_time, outs). The layout of a slot is fixed by its
 *     first message in the call: layout(frame_len) -> (payload size, frame_id offset, vector offsets,
 *     scales). Each message must be a Message record of the slot's channel with that payload size and
 *     frame_id length, little-endian CDR (bytes 00 01). Written: time = sec + nanosec * 1e-9 (s),
 *     log_time (ns) only where that stamp is zero (the only case it is read: other pages stay untouched),
 *     outs[j] = the 3 float64 at payload offset vectors[j], times scales[j] unless it is 1.0.
 *     Returns, per slot, (frame_id bytes of its first message or None, a stamp is not zero, a stamp is
 *     smaller than the one before it in the same entry). Before decoding a chunk, its records are walked
 *     one by one: the messages of each slot's channel must be exactly those its index lists, in order.
 *     On a failure, (k, what, reason) for chunk k: what 0 when its records could not be decompressed or
 *     have the wrong length (the caller decompresses it again to say why), 1 when its messages do not
 *     fit this decode (reason: why; the caller uses the general reader), 2 when its records and its
 *     message indexes disagree (the caller reads the records). Rows are not promised anything after a
 *     failure.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <sys/mman.h>
#include <unistd.h>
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
                               double *time, uint64_t *log_time, double **outs, int *stamped, int *unsorted) {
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
        else
            *stamped = 1;
        if (i && time[i] < time[i - 1])
            *unsorted = 1;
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

/* ------------------------------------------------------------------------------------------------ scan */

#define CHUNK_COLUMNS 9   /* position, start, end, uncompressed size, crc, compression, checksum, first, count */
#define ENTRY_COLUMNS 7   /* chunk, channel, source, pairs position, offsets, slot, row */
enum { C_POS, C_START, C_END, C_USIZE, C_CRC, C_COMPRESSION, C_CHECKSUM, C_FIRST, C_COUNT };
enum { E_CHUNK, E_CHANNEL, E_SOURCE, E_AT, E_COUNT, E_SLOT, E_ROW };

/* Little-endian reads that do not depend on the host's byte order (the scan runs everywhere). */
static uint64_t le64(const unsigned char *p) {
    uint64_t v = 0;
    for (int i = 7; i >= 0; i--) v = (v << 8) | p[i];
    return v;
}
static uint32_t le32(const unsigned char *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static uint16_t le16(const unsigned char *p) { return (uint16_t)(p[0] | p[1] << 8); }

/* Rows of int64 (n values used) in a bytearray grown by a quarter at a time and handed out as it is: a
 * 100 M-sample MCAP has 10^6 chunks, whose tables are then held once, not two or three times. */
typedef struct { PyObject *obj; int64_t *v; Py_ssize_t n; } Table;

static int table_row(Table *t, int columns) {
    const Py_ssize_t need = (t->n + columns) * (Py_ssize_t)sizeof(int64_t);
    if (!t->obj && !(t->obj = PyByteArray_FromStringAndSize(NULL, 0)))
        return -1;
    if (need > PyByteArray_GET_SIZE(t->obj) &&
        PyByteArray_Resize(t->obj, need + need / 4 + 64 * columns * (Py_ssize_t)sizeof(int64_t)) < 0)
        return -1;
    t->v = (int64_t *)PyByteArray_AS_STRING(t->obj);
    memset(t->v + t->n, 0, (size_t)columns * sizeof(int64_t));
    t->n += columns;
    return 0;
}

static PyObject *table_bytes(Table *t) {   /* a new reference to the table, cut to its rows */
    if (!t->obj && !(t->obj = PyByteArray_FromStringAndSize(NULL, 0)))
        return NULL;
    if (PyByteArray_Resize(t->obj, t->n * (Py_ssize_t)sizeof(int64_t)) < 0)
        return NULL;
    Py_INCREF(t->obj);
    return t->obj;
}

/* The index of ``name`` in ``names`` (a list of str), appended when new; ``raw`` keeps the bytes. */
static Py_ssize_t compression_code(PyObject *names, PyObject *raw, const unsigned char *name, uint32_t len) {
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(raw); i++) {
        PyObject *known = PyList_GET_ITEM(raw, i);
        if (PyBytes_GET_SIZE(known) == (Py_ssize_t)len && !memcmp(PyBytes_AS_STRING(known), name, len))
            return i;
    }
    PyObject *bytes = PyBytes_FromStringAndSize((const char *)name, len);
    PyObject *text = PyUnicode_DecodeUTF8((const char *)name, len, "replace");
    int failed = !bytes || !text || PyList_Append(raw, bytes) < 0 || PyList_Append(names, text) < 0;
    Py_XDECREF(bytes);
    Py_XDECREF(text);
    return failed ? -1 : PyList_GET_SIZE(raw) - 1;
}

static PyObject *scan(PyObject *self, PyObject *args) {
    Py_buffer buffer;
    PyObject *arg;
    int drop = 0;     /* a memory-mapped file: hand the pages walked past back to the kernel as the walk goes */
    if (!PyArg_ParseTuple(args, "O|p", &arg, &drop) || PyObject_GetBuffer(arg, &buffer, PyBUF_SIMPLE) < 0)
        return NULL;
    const long page = sysconf(_SC_PAGESIZE);
    uint64_t dropped = 0;
    const unsigned char *d = buffer.buf;
    const uint64_t size = (uint64_t)buffer.len;
    Table chunks = {0}, entries = {0};
    PyObject *names = PyList_New(0), *raw = PyList_New(0), *records = PyList_New(0), *result = NULL;
    PyObject *truncated = Py_None, *error = Py_None;
    Py_INCREF(truncated);
    Py_INCREF(error);
    int loose = 0;
    PyObject *data_end = Py_None;
    Py_INCREF(data_end);
    if (!names || !raw || !records)
        goto done;
    uint64_t pos = 8;   /* after the magic */
    while (pos < size) {
        if (size - pos < 9) {
            Py_SETREF(truncated, PyLong_FromUnsignedLongLong(pos));
            break;
        }
        const unsigned opcode = d[pos];
        const uint64_t length = le64(d + pos + 1), body = pos + 9;
        if (length > size - body) {
            Py_SETREF(truncated, PyLong_FromUnsignedLongLong(pos));
            break;
        }
        const uint64_t end = body + length;
        if (opcode == 0x07 && chunks.n && length >= 6) {             /* message index of the last chunk */
            int64_t *chunk = chunks.v + chunks.n - CHUNK_COLUMNS;
            const uint16_t channel = le16(d + body);
            const uint64_t pairs = le32(d + body + 2) < length - 6 ? le32(d + body + 2) : length - 6;
            int64_t *row = NULL;
            for (int64_t i = chunk[C_FIRST]; i < chunk[C_FIRST] + chunk[C_COUNT]; i++)
                if (entries.v[i * ENTRY_COLUMNS + E_CHANNEL] == channel)
                    row = entries.v + i * ENTRY_COLUMNS;      /* a later index replaces the earlier one */
            if (!row) {
                if (table_row(&entries, ENTRY_COLUMNS) < 0)
                    goto done;
                chunk = chunks.v + chunks.n - CHUNK_COLUMNS;
                row = entries.v + entries.n - ENTRY_COLUMNS;
                chunk[C_COUNT]++;
            }
            row[E_CHUNK] = chunks.n / CHUNK_COLUMNS - 1;
            row[E_CHANNEL] = channel;
            row[E_SOURCE] = 0;
            row[E_AT] = (int64_t)(body + 6);
            row[E_COUNT] = (int64_t)(pairs / 8 / 2);
            row[E_SLOT] = -1;
            row[E_ROW] = 0;
        } else if (opcode == 0x06) {                                 /* chunk */
            uint64_t usize = 0, crc = 0, clen = length;
            if (length >= 40) {
                usize = le64(d + body + 16);
                crc = le32(d + body + 24);
                clen = le32(d + body + 28);
            }
            if (clen + 40 > length) {
                Py_SETREF(error, Py_BuildValue("(Ki)", (unsigned long long)pos, 1));
                break;
            }
            const uint64_t rlen = le64(d + body + 32 + clen), start = body + 40 + clen;
            if (rlen > end - start) {
                Py_SETREF(error, Py_BuildValue("(Ki)", (unsigned long long)pos, 2));
                break;
            }
            Py_ssize_t code = compression_code(names, raw, d + body + 32, (uint32_t)clen);
            if (code < 0 || table_row(&chunks, CHUNK_COLUMNS) < 0)
                goto done;
            int64_t *row = chunks.v + chunks.n - CHUNK_COLUMNS;
            row[C_POS] = (int64_t)pos, row[C_START] = (int64_t)start, row[C_END] = (int64_t)(start + rlen);
            row[C_USIZE] = (int64_t)usize, row[C_CRC] = (int64_t)crc, row[C_COMPRESSION] = code;
            /* a zstd frame (magic 28 b5 2f fd) whose descriptor says it carries a content checksum */
            row[C_CHECKSUM] = clen == 4 && !memcmp(d + body + 32, "zstd", 4) && rlen >= 5 &&
                              !memcmp(d + start, "\x28\xb5\x2f\xfd", 4) && (d[start + 4] & 0x04);
            row[C_FIRST] = entries.n / ENTRY_COLUMNS, row[C_COUNT] = 0;
        } else if (opcode == 0x03 || opcode == 0x04 || opcode == 0x0C) {   /* schema, channel, metadata */
            PyObject *item = Py_BuildValue("(IKKK)", opcode, (unsigned long long)pos, (unsigned long long)body,
                                           (unsigned long long)end);
            if (!item || PyList_Append(records, item) < 0) {
                Py_XDECREF(item);
                goto done;
            }
            Py_DECREF(item);
        } else if (opcode == 0x05) {
            loose = 1;
        } else if (opcode == 0x0F) {
            Py_SETREF(data_end, PyLong_FromUnsignedLongLong(pos));
            if (!data_end)
                goto done;
        } else if (opcode == 0x02) {
            break;
        }
        pos = end;
        if (drop && pos - dropped >= (8u << 20)) {
            const uint64_t stop = pos - pos % (uint64_t)page;
            madvise((void *)(d + dropped), stop - dropped, MADV_DONTNEED);
            dropped = stop;
        }
    }
    if (!truncated || !error || !data_end)
        goto done;
    PyObject *chunk_table = table_bytes(&chunks), *entry_table = table_bytes(&entries);
    if (chunk_table && entry_table)
        result = Py_BuildValue("(OOOOOOOO)", chunk_table, entry_table, names, records, loose ? Py_True : Py_False,
                               data_end, truncated, error);
    Py_XDECREF(chunk_table);
    Py_XDECREF(entry_table);
done:
    Py_XDECREF(chunks.obj);
    Py_XDECREF(entries.obj);
    Py_XDECREF(names);
    Py_XDECREF(raw);
    Py_XDECREF(records);
    Py_XDECREF(truncated);
    Py_XDECREF(error);
    Py_XDECREF(data_end);
    PyBuffer_Release(&buffer);
    return result;
}

/* ------------------------------------------------------------------------------------------------ walk */

static PyObject *walk(PyObject *self, PyObject *arg) {
    Py_buffer buffer;
    if (PyObject_GetBuffer(arg, &buffer, PyBUF_SIMPLE) < 0)
        return NULL;
    const unsigned char *d = buffer.buf;
    const uint64_t size = (uint64_t)buffer.len;
    Table messages = {0};
    PyObject *definitions = PyList_New(0), *broken = Py_None, *result = NULL;
    Py_INCREF(broken);
    if (!definitions)
        goto done;
    uint64_t pos = 0;
    while (pos < size) {
        const uint64_t length = size - pos >= 9 ? le64(d + pos + 1) : 0;
        if (size - pos < 9 || length > size - pos - 9) {
            Py_SETREF(broken, PyLong_FromUnsignedLongLong(pos));
            if (!broken)
                goto done;
            break;
        }
        const unsigned opcode = d[pos];
        if (opcode == 0x05 && length >= 2) {
            if (table_row(&messages, 2) < 0)
                goto done;
            messages.v[messages.n - 2] = (int64_t)pos;
            messages.v[messages.n - 1] = le16(d + pos + 9);
        } else if (opcode == 0x03 || opcode == 0x04) {
            PyObject *item = Py_BuildValue("(IKK)", opcode, (unsigned long long)(pos + 9),
                                           (unsigned long long)(pos + 9 + length));
            if (!item || PyList_Append(definitions, item) < 0) {
                Py_XDECREF(item);
                goto done;
            }
            Py_DECREF(item);
        }
        pos += 9 + length;
    }
    PyObject *table = table_bytes(&messages);
    if (table)
        result = Py_BuildValue("(OOO)", table, definitions, broken);
    Py_XDECREF(table);
done:
    Py_XDECREF(messages.obj);
    Py_XDECREF(definitions);
    Py_XDECREF(broken);
    PyBuffer_Release(&buffer);
    return result;
}

/* ------------------------------------------------------------------------------------- decode_chunks */

typedef struct { const unsigned char *offs; int64_t n, next; } Listed;   /* a slot's index in one chunk */

/* Whether the chunk's records, walked one by one, hold exactly the messages its indexes list for each
 * slot's channel, in the same order (``listed[s]``: the slot's (time, offset) pairs, n of them; n = 0
 * where the chunk has no index for it). The walk stops at a record that runs past the chunk's end (as
 * mcap.scan.walk_records does). */
static int index_agrees(const unsigned char *rec, uint64_t len, const unsigned *channels, Listed *listed,
                        Py_ssize_t nslots) {
    uint64_t pos = 0;
    while (pos < len) {
        if (len - pos < 9)
            break;
        const uint64_t length = u64(rec + pos + 1);
        if (length > len - pos - 9)
            break;
        if (rec[pos] == 0x05 && length >= 2) {
            const unsigned channel = u16(rec + pos + 9);
            for (Py_ssize_t s = 0; s < nslots; s++) {
                if (channels[s] != channel)
                    continue;
                Listed *l = &listed[s];
                if (l->next >= l->n || u64(l->offs + 16 * l->next + 8) != pos)
                    return 0;
                l->next++;
            }
        }
        pos += 9 + length;
    }
    for (Py_ssize_t s = 0; s < nslots; s++)
        if (listed[s].next != listed[s].n)
            return 0;
    return 1;
}

typedef struct {
    unsigned channel;
    PyObject *layout;                 /* layout(frame_len) -> (size, frame_id offset, vectors, scales) */
    Py_buffer time, log_time, outs[MAX_VECTORS];
    int nouts, fixed;                 /* fixed: the layout below is known (first message seen) */
    uint64_t size;
    uint32_t frame_len;
    Py_ssize_t vec[MAX_VECTORS];
    double scale[MAX_VECTORS];
    Py_ssize_t rows;                  /* rows in the output buffers */
    PyObject *frame_id;               /* bytes of the first message's frame_id, or NULL */
    int stamped, unsorted;            /* a stamp is not zero; a stamp is smaller than the one before */
} Slot;

static void release_slots(Slot *slots, Py_ssize_t n) {
    for (Py_ssize_t s = 0; s < n; s++) {
        for (int j = 0; j < slots[s].nouts; j++)
            PyBuffer_Release(&slots[s].outs[j]);
        if (slots[s].time.obj) PyBuffer_Release(&slots[s].time);
        if (slots[s].log_time.obj) PyBuffer_Release(&slots[s].log_time);
        Py_XDECREF(slots[s].frame_id);
    }
    PyMem_Free(slots);
}

static int open_slot(Slot *slot, PyObject *spec) {
    PyObject *time, *log_time, *outs;
    if (!PyArg_ParseTuple(spec, "IOOOO!", &slot->channel, &slot->layout, &time, &log_time, &PyTuple_Type, &outs))
        return -1;
    if (PyTuple_GET_SIZE(outs) > MAX_VECTORS) {
        PyErr_SetString(PyExc_ValueError, "at most 4 vectors per slot");
        return -1;
    }
    if (PyObject_GetBuffer(time, &slot->time, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0 ||
        PyObject_GetBuffer(log_time, &slot->log_time, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    slot->rows = slot->time.len / 8 < slot->log_time.len / 8 ? slot->time.len / 8 : slot->log_time.len / 8;
    for (; slot->nouts < PyTuple_GET_SIZE(outs); slot->nouts++) {
        Py_buffer *out = &slot->outs[slot->nouts];
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(outs, slot->nouts), out, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
            return -1;
        if (out->len / 24 < slot->rows)
            slot->rows = out->len / 24;
    }
    return 0;
}

/* The layout of ``slot`` from the first message, at ``off`` in ``rec``: NULL, or why it does not fit
 * (the fast path then uses the general reader); -1 in *failed on a Python error. */
static const char *fix_layout(Slot *slot, const unsigned char *rec, uint64_t len, uint64_t off, int *failed) {
    if (len < 47 || off > len - 47)
        return "message index points outside the chunk";
    const uint64_t length = u64(rec + off + 1);
    const uint32_t frame_len = u32(rec + off + 43);
    if (rec[off] != 0x05 || (uint64_t)frame_len + 38 > length)   /* 47 + frame_len > 9 + length */
        return "message index does not point at a message with a frame_id inside it";
    PyObject *layout = PyObject_CallFunction(slot->layout, "k", (unsigned long)frame_len);
    unsigned long long size;
    Py_ssize_t frame_at;
    PyObject *vectors, *scales;
    if (!layout || !PyArg_ParseTuple(layout, "KnO!O!", &size, &frame_at, &PyTuple_Type, &vectors,
                                     &PyTuple_Type, &scales))
        goto error;
    if (PyTuple_GET_SIZE(vectors) != slot->nouts || PyTuple_GET_SIZE(scales) != slot->nouts) {
        PyErr_SetString(PyExc_ValueError, "a layout must have one vector per output");
        goto error;
    }
    for (int j = 0; j < slot->nouts; j++) {
        slot->vec[j] = PyLong_AsSsize_t(PyTuple_GET_ITEM(vectors, j));
        slot->scale[j] = PyFloat_AsDouble(PyTuple_GET_ITEM(scales, j));
        if (PyErr_Occurred())
            goto error;
        if (slot->vec[j] < 16 || (uint64_t)slot->vec[j] + 24 > size) {
            PyErr_SetString(PyExc_ValueError, "vector offset outside the payload");
            goto error;
        }
    }
    /* frame_id without its NUL, as Python slices it: records[start:start + frame_len - 1] */
    uint64_t start = off + HEADER + (uint64_t)(frame_at < 0 ? 0 : frame_at), stop = start;
    if (start > len) start = stop = len;
    else if (frame_len >= 1) stop = start + frame_len - 1 < len ? start + frame_len - 1 : len;
    slot->frame_id = PyBytes_FromStringAndSize((const char *)rec + start, (Py_ssize_t)(stop - start));
    if (!slot->frame_id)
        goto error;
    Py_DECREF(layout);
    slot->size = size, slot->frame_len = frame_len, slot->fixed = 1;
    return NULL;
error:
    Py_XDECREF(layout);
    *failed = 1;
    return NULL;
}

static PyObject *decode_chunks(PyObject *self, PyObject *args) {
    PyObject *data_obj, *extra_obj, *chunks_obj, *entries_obj, *numbers_obj, *decompress, *fetch, *specs;
    if (!PyArg_ParseTuple(args, "OOOOOOOO!", &data_obj, &extra_obj, &chunks_obj, &entries_obj, &numbers_obj,
                          &decompress, &fetch, &PyTuple_Type, &specs))
        return NULL;
    if (!little_endian())
        return Py_BuildValue("(ns)", (Py_ssize_t)0, "big-endian host");
    Py_buffer data = {0}, extra = {0}, chunks = {0}, entries = {0}, numbers = {0};
    PyObject *result = NULL;
    const Py_ssize_t nslots = PyTuple_GET_SIZE(specs);
    Slot *slots = PyMem_Calloc(nslots ? (size_t)nslots : 1, sizeof(Slot));
    Listed *listed = PyMem_Calloc(nslots ? (size_t)nslots : 1, sizeof(Listed));
    unsigned *channels = PyMem_Calloc(nslots ? (size_t)nslots : 1, sizeof(unsigned));
    if (!slots || !listed || !channels) {
        PyMem_Free(slots);
        PyMem_Free(listed);
        PyMem_Free(channels);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t s = 0; s < nslots; s++) {
        if (open_slot(&slots[s], PyTuple_GET_ITEM(specs, s)) < 0)
            goto done;
        channels[s] = slots[s].channel;
    }
    if (PyObject_GetBuffer(data_obj, &data, PyBUF_SIMPLE) < 0 ||
        PyObject_GetBuffer(extra_obj, &extra, PyBUF_SIMPLE) < 0 ||
        PyObject_GetBuffer(chunks_obj, &chunks, PyBUF_SIMPLE) < 0 ||
        PyObject_GetBuffer(entries_obj, &entries, PyBUF_SIMPLE) < 0 ||
        PyObject_GetBuffer(numbers_obj, &numbers, PyBUF_SIMPLE) < 0)
        goto done;
    const Py_ssize_t nchunks = chunks.len / (CHUNK_COLUMNS * 8), nentries = entries.len / (ENTRY_COLUMNS * 8);
    const int64_t *table = chunks.buf, *entry = entries.buf, *number = numbers.buf;
    for (Py_ssize_t i = 0; i < numbers.len / 8; i++) {
        const int64_t k = number[i];
        if (k < 0 || k >= nchunks) {
            PyErr_SetString(PyExc_ValueError, "chunk number outside the table");
            goto done;
        }
        const int64_t *chunk = table + k * CHUNK_COLUMNS;
        if (chunk[C_FIRST] < 0 || chunk[C_COUNT] < 0 || chunk[C_FIRST] > nentries - chunk[C_COUNT]) {
            PyErr_SetString(PyExc_ValueError, "chunk entries outside the entry table");
            goto done;
        }
        PyObject *records_obj;
        if (chunk[C_CHECKSUM] == 1) {
            if (chunk[C_START] < 0 || chunk[C_START] > chunk[C_END] || chunk[C_END] > data.len) {
                PyErr_SetString(PyExc_ValueError, "chunk records outside the data");
                goto done;
            }
            PyObject *view = PyMemoryView_FromMemory((char *)data.buf + chunk[C_START],
                                                     (Py_ssize_t)(chunk[C_END] - chunk[C_START]), PyBUF_READ);
            records_obj = view ? PyObject_CallFunction(decompress, "OK", view,
                                                       (unsigned long long)chunk[C_USIZE]) : NULL;
            Py_XDECREF(view);
            if (!records_obj) {
                if (!PyErr_ExceptionMatches(PyExc_Exception))
                    goto done;
                PyErr_Clear();                       /* the caller decompresses it again to say why */
                result = Py_BuildValue("(LiO)", (long long)k, 0, Py_None);
                goto done;
            }
        } else if (!(records_obj = PyObject_CallFunction(fetch, "L", (long long)k))) {
            goto done;
        }
        Py_buffer records;
        if (PyObject_GetBuffer(records_obj, &records, PyBUF_SIMPLE) < 0) {
            Py_DECREF(records_obj);
            goto done;
        }
        const char *reason = NULL;
        int failed = 0, agrees = 1;
        if (chunk[C_CHECKSUM] == 1 && (uint64_t)records.len != (uint64_t)chunk[C_USIZE]) {
            result = Py_BuildValue("(LiO)", (long long)k, 0, Py_None);
            failed = 1;
        }
        for (Py_ssize_t s = 0; s < nslots; s++)
            listed[s].offs = NULL, listed[s].n = listed[s].next = 0;
        /* the entries checked; the records walked against the indexes (the GIL released); the layouts this
         * chunk fixes (the GIL held); then every message (the GIL released) */
        for (int64_t e = chunk[C_FIRST]; !failed && e < chunk[C_FIRST] + chunk[C_COUNT]; e++) {
            const int64_t *row = entry + e * ENTRY_COLUMNS;
            if (row[E_SLOT] < 0 || row[E_COUNT] <= 0)
                continue;
            Slot *slot = row[E_SLOT] < nslots ? &slots[row[E_SLOT]] : NULL;
            const Py_buffer *source = row[E_SOURCE] == 1 ? &extra : &data;
            if (!slot || row[E_AT] < 0 || row[E_COUNT] > (source->len - row[E_AT]) / 16 ||
                row[E_ROW] < 0 || row[E_ROW] > slot->rows - row[E_COUNT]) {
                PyErr_SetString(PyExc_ValueError, "an entry outside its slot, offsets or rows");
                failed = 1;
                break;
            }
            listed[row[E_SLOT]].offs = (const unsigned char *)source->buf + row[E_AT];
            listed[row[E_SLOT]].n = row[E_COUNT];
        }
        if (!failed) {
            Py_BEGIN_ALLOW_THREADS
            agrees = index_agrees(records.buf, (uint64_t)records.len, channels, listed, nslots);
            Py_END_ALLOW_THREADS
        }
        for (int64_t e = chunk[C_FIRST]; agrees && !failed && !reason && e < chunk[C_FIRST] + chunk[C_COUNT]; e++) {
            const int64_t *row = entry + e * ENTRY_COLUMNS;
            if (row[E_SLOT] < 0 || row[E_COUNT] <= 0 || slots[row[E_SLOT]].fixed)
                continue;
            Slot *slot = &slots[row[E_SLOT]];
            const Py_buffer *source = row[E_SOURCE] == 1 ? &extra : &data;
            reason = fix_layout(slot, records.buf, (uint64_t)records.len,
                                u64((const unsigned char *)source->buf + row[E_AT] + 8), &failed);
        }
        Py_BEGIN_ALLOW_THREADS
        for (int64_t e = chunk[C_FIRST]; agrees && !failed && !reason && e < chunk[C_FIRST] + chunk[C_COUNT]; e++) {
            const int64_t *row = entry + e * ENTRY_COLUMNS;
            if (row[E_SLOT] < 0 || row[E_COUNT] <= 0)
                continue;
            Slot *slot = &slots[row[E_SLOT]];
            const Py_buffer *source = row[E_SOURCE] == 1 ? &extra : &data;
            const Py_ssize_t at = row[E_ROW];
            double *outs[MAX_VECTORS];
            for (int j = 0; j < slot->nouts; j++)
                outs[j] = (double *)slot->outs[j].buf + 3 * at;
            reason = decode_loop(records.buf, records.len, (const char *)source->buf + row[E_AT] + 8, row[E_COUNT],
                                 16, slot->channel, slot->size, slot->frame_len, slot->vec, slot->scale, slot->nouts,
                                 (double *)slot->time.buf + at, (uint64_t *)slot->log_time.buf + at, outs,
                                 &slot->stamped, &slot->unsorted);
        }
        Py_END_ALLOW_THREADS
        PyBuffer_Release(&records);
        Py_DECREF(records_obj);
        if (failed)
            goto done;          /* a Python error, or result set */
        if (reason || !agrees) {
            result = reason ? Py_BuildValue("(Lis)", (long long)k, 1, reason)
                            : Py_BuildValue("(LiO)", (long long)k, 2, Py_None);
            goto done;
        }
    }
    result = PyList_New(nslots);
    for (Py_ssize_t s = 0; result && s < nslots; s++) {
        PyObject *item = Py_BuildValue("(OOO)", slots[s].frame_id ? slots[s].frame_id : Py_None,
                                       slots[s].stamped ? Py_True : Py_False, slots[s].unsorted ? Py_True : Py_False);
        if (!item) {
            Py_CLEAR(result);
            break;
        }
        PyList_SET_ITEM(result, s, item);
    }
done:
    if (numbers.obj) PyBuffer_Release(&numbers);
    if (entries.obj) PyBuffer_Release(&entries);
    if (chunks.obj) PyBuffer_Release(&chunks);
    if (extra.obj) PyBuffer_Release(&extra);
    if (data.obj) PyBuffer_Release(&data);
    release_slots(slots, nslots);
    PyMem_Free(listed);
    PyMem_Free(channels);
    return result;
}

static PyMethodDef methods[] = {
    {"scan", scan, METH_VARARGS, "Walk the top-level records of an MCAP file: chunk and message index tables."},
    {"decode_chunks", decode_chunks, METH_VARARGS, "Decompress chunks and decode their messages into output rows."},
    {"walk", walk, METH_O, "Walk a chunk's records: its messages (offset, channel), Schema/Channel records."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_mcapfast", NULL, -1, methods};

PyMODINIT_FUNC PyInit__mcapfast(void) { return PyModule_Create(&module); }
