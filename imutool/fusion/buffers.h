/* Shared by the filter extensions: a numpy argument as a checked C buffer. Include after Python.h and
 * define BUFFER_OWNER (the name that error messages start with) first. */
#ifndef IMUTOOL_BUFFERS_H
#define IMUTOOL_BUFFERS_H

/* Fill ``view`` with ``obj`` as a C-contiguous buffer of ``count`` float64 (kind 'd') or uint8/bool
 * (kind 'b') items, writable when asked; else a ValueError naming ``name`` and -1. */
static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, char kind, Py_ssize_t count, int writable)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    Py_ssize_t itemsize = kind == 'd' ? (Py_ssize_t)sizeof(double) : 1;
    const char *fmt = view->format ? view->format : "B";
    if (fmt[0] == '<' || fmt[0] == '=' || fmt[0] == '@') fmt++;
    int ok = view->itemsize == itemsize && (kind == 'd' ? fmt[0] == 'd' : (fmt[0] == 'B' || fmt[0] == '?'));
    if (!ok || view->len != count * itemsize) {
        PyErr_Format(PyExc_ValueError, BUFFER_OWNER ": %s must be a contiguous %s buffer of %zd items", name,
                     kind == 'd' ? "float64" : "uint8", count);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* get_buffer for each of ``count`` arguments (those from ``first_writable`` on writable); an ``optional`` one
 * given as None gets a NULL view. Returns how many views it filled: ``count``, or fewer with an exception set
 * (release views[0..returned) with release_buffers either way). */
static int get_buffers(int count, PyObject *const objs[], Py_buffer views[], const char *const names[],
                       const char kinds[], const Py_ssize_t counts[], const int optional[], int first_writable)
{
    for (int i = 0; i < count; i++) {
        if (objs[i] == Py_None && optional[i]) {
            views[i].buf = NULL;
            views[i].obj = NULL;
        } else if (get_buffer(objs[i], &views[i], names[i], kinds[i], counts[i], i >= first_writable) < 0) {
            return i;
        }
    }
    return count;
}

#endif
