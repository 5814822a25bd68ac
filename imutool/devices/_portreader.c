/* A serial port read by a thread of its own, without the GIL, into a growing buffer (imutool.devices).
 *
 * Reader(fd) starts a POSIX thread that waits on the file descriptor ``fd`` (an open, non-blocking
 * serial port) and reads whatever arrives at once, as ``cat`` would: a busy interpreter (parsing, a
 * writer thread holding the GIL, a machine under load) never leaves the bytes in the kernel's small
 * tty buffer, where a sender would be held back (pty) or bytes dropped (UART).
 *
 *     take(timeout) -> bytes   everything read so far; waits up to ``timeout`` s (GIL released) for a
 *                              first byte; b"" when nothing came. Once the buffer is empty and the port
 *                              failed, raises OSError (errno of the failed read, or EIO "returned no
 *                              data" for a closed line).
 *     stop()                   ends the thread (within POLL_MS) and waits for it; safe to call twice.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <poll.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#define POLL_MS 50
#define PIECE 65536

typedef struct {
    PyObject_HEAD
    int fd;
    pthread_t thread;
    int running;                 /* the thread was started and not joined */
    pthread_mutex_t lock;
    pthread_cond_t arrived;
    char *data;                  /* bytes read, not taken yet */
    size_t size, capacity;
    int error;                   /* errno of the failure that ended reading (-1: no data on a ready port) */
    int stopping;
} Reader;

static int append(Reader *r, const char *piece, size_t n) {
    if (r->size + n > r->capacity) {
        size_t capacity = r->capacity ? r->capacity : PIECE;
        while (capacity < r->size + n) capacity *= 2;
        char *grown = realloc(r->data, capacity);
        if (!grown) return -1;
        r->data = grown;
        r->capacity = capacity;
    }
    memcpy(r->data + r->size, piece, n);
    r->size += n;
    return 0;
}

static void *run(void *arg) {
    Reader *r = arg;
    char piece[PIECE];
    for (;;) {
        pthread_mutex_lock(&r->lock);
        int stopping = r->stopping;
        pthread_mutex_unlock(&r->lock);
        if (stopping) break;
        struct pollfd p = {r->fd, POLLIN, 0};
        int ready = poll(&p, 1, POLL_MS);
        if (ready < 0 && errno == EINTR) continue;
        int failure = 0;
        ssize_t n = 0;
        if (ready < 0) {
            failure = errno;
        } else if (ready > 0) {
            n = read(r->fd, piece, sizeof piece);
            if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR)) n = 0;
            else if (n < 0) failure = errno;
            else if (n == 0) failure = -1;        /* ready to read but no data: the line was closed */
        }
        if (n == 0 && !failure) continue;
        pthread_mutex_lock(&r->lock);
        if (n > 0 && append(r, piece, (size_t)n) < 0) failure = ENOMEM;
        if (failure) r->error = failure;
        pthread_cond_broadcast(&r->arrived);
        pthread_mutex_unlock(&r->lock);
        if (failure) break;
    }
    return NULL;
}

static int Reader_init(Reader *self, PyObject *args, PyObject *kwds) {
    if (!PyArg_ParseTuple(args, "i", &self->fd)) return -1;
    if (self->running) {
        PyErr_SetString(PyExc_RuntimeError, "Reader already started");
        return -1;
    }
    pthread_mutex_init(&self->lock, NULL);
    pthread_cond_init(&self->arrived, NULL);
    int failed = pthread_create(&self->thread, NULL, run, self);
    if (failed) {
        errno = failed;
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    self->running = 1;
    return 0;
}

static void stop_thread(Reader *self) {
    if (!self->running) return;
    pthread_mutex_lock(&self->lock);
    self->stopping = 1;
    pthread_mutex_unlock(&self->lock);
    Py_BEGIN_ALLOW_THREADS
    pthread_join(self->thread, NULL);
    Py_END_ALLOW_THREADS
    self->running = 0;
}

static PyObject *Reader_stop(Reader *self, PyObject *unused) {
    stop_thread(self);
    Py_RETURN_NONE;
}

static PyObject *Reader_take(Reader *self, PyObject *args) {
    double timeout = 0.0;
    if (!PyArg_ParseTuple(args, "|d", &timeout)) return NULL;
    char *data = NULL;
    size_t size = 0;
    int error = 0;
    Py_BEGIN_ALLOW_THREADS
    pthread_mutex_lock(&self->lock);
    if (self->size == 0 && !self->error && timeout > 0 && self->running) {
        struct timespec until;
        clock_gettime(CLOCK_REALTIME, &until);
        long long ns = until.tv_nsec + (long long)(timeout * 1e9);
        until.tv_sec += (time_t)(ns / 1000000000LL);
        until.tv_nsec = (long)(ns % 1000000000LL);
        while (self->size == 0 && !self->error)
            if (pthread_cond_timedwait(&self->arrived, &self->lock, &until) == ETIMEDOUT) break;
    }
    if (self->size) {                /* hand the buffer over; the thread starts a new one */
        data = self->data;
        size = self->size;
        self->data = NULL;
        self->size = self->capacity = 0;
    } else {
        error = self->error;
    }
    pthread_mutex_unlock(&self->lock);
    Py_END_ALLOW_THREADS
    if (data) {
        PyObject *out = PyBytes_FromStringAndSize(data, (Py_ssize_t)size);
        free(data);
        return out;
    }
    if (!error) return PyBytes_FromStringAndSize("", 0);
    if (error == -1) {
        PyErr_SetString(PyExc_OSError, "device reports readiness to read but returned no data "
                                       "(device disconnected?)");
        return NULL;
    }
    errno = error;
    return PyErr_SetFromErrno(PyExc_OSError);
}

static void Reader_dealloc(Reader *self) {
    stop_thread(self);
    free(self->data);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef Reader_methods[] = {
    {"take", (PyCFunction)Reader_take, METH_VARARGS, "take(timeout=0) -> bytes read so far"},
    {"stop", (PyCFunction)Reader_stop, METH_NOARGS, "stop() -> end the reading thread"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ReaderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "imutool.devices._portreader.Reader",
    .tp_basicsize = sizeof(Reader),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Reader(fd): a thread reading fd into a buffer; take(timeout), stop()",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Reader_init,
    .tp_dealloc = (destructor)Reader_dealloc,
    .tp_methods = Reader_methods,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_portreader", NULL, -1, NULL};

PyMODINIT_FUNC PyInit__portreader(void) {
    if (PyType_Ready(&ReaderType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    Py_INCREF(&ReaderType);
    if (PyModule_AddObject(m, "Reader", (PyObject *)&ReaderType) < 0) {
        Py_DECREF(&ReaderType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
