/* Batch orientation filters over whole arrays (C99, CPython buffer protocol, no Python objects in the loop).
 *
 * Conventions: quaternions [w, x, y, z] (Hamilton), body→earth. Gyroscope rad/s, accelerometer any unit
 * (specific force: at rest it points up), magnetometer any unit. Every row of the output is the orientation
 * after the update with that row's sample, integrated over dt[i] seconds.
 * NaN handling (per sample): NaN gyro → the orientation is held; NaN or zero acc → gyro only (no
 * correction); NaN or zero mag → 6D correction for that sample. An infinite value, or a dt that is not
 * positive and finite, stops the loop: the kernel returns (array name, index) and the caller raises.
 *
 * madgwick: Madgwick 2010 report, gradient-descent step; earth frame NWU (gravity reference +z, field in the
 *           x-z plane). xio=1 reproduces the x-io C code, whose _2bx/_2bz variables hold bx/bz.
 * mahony:   Mahony et al. 2008 explicit complementary filter (Kp, Ki integral of the error); earth frame NWU.
 * ecompass: DCM rows (north, east, down) from acc and mag, sample by sample; earth frame NED; samples whose
 *           |acc| leaves [min_acc, max_acc] (acc units) hold the last good orientation (NaN before the first).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <string.h>

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* A C-contiguous float64 buffer of shape (n, cols) (cols = 0: shape (n,)); n < 0: any length. */
static int get_array(PyObject *obj, Buf *buf, Py_ssize_t n, int cols, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    buf->held = 0;
    if (PyObject_GetBuffer(obj, &buf->view, flags) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: expected a C-contiguous%s float64 array", name,
                     writable ? " writable" : "");
        return -1;
    }
    buf->held = 1;
    Py_buffer *v = &buf->view;
    int ok = v->itemsize == 8 && v->format && strcmp(v->format, "d") == 0;
    if (ok && cols == 0) ok = v->ndim == 1 && (n < 0 || v->shape[0] == n);
    if (ok && cols > 0) ok = v->ndim == 2 && v->shape[1] == cols && (n < 0 || v->shape[0] == n);
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "%s: expected float64 of shape (%zd%s)", name, n,
                     cols == 0 ? "," : cols == 3 ? ", 3" : ", 4");
        PyBuffer_Release(v);
        buf->held = 0;
        return -1;
    }
    return 0;
}

static void release(Buf *buf) {
    if (buf->held) PyBuffer_Release(&buf->view);
    buf->held = 0;
}

static inline int finite3(const double *v) { return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]); }

static inline int inf3(const double *v) { return isinf(v[0]) || isinf(v[1]) || isinf(v[2]); }

/* Normalises v in place; returns 0 (and leaves v) when v is zero or not finite. */
static inline int unit3(double *v) {
    double n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    if (!(n2 > 0.0) || !isfinite(n2)) return 0;
    double r = 1.0 / sqrt(n2);
    v[0] *= r; v[1] *= r; v[2] *= r;
    return 1;
}

static inline void unit4(double *q) {
    double r = 1.0 / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    q[0] *= r; q[1] *= r; q[2] *= r; q[3] *= r;
}

/* Bad input found by a filter loop (the caller raises the user-facing error). */
enum { BAD_NONE, BAD_GYR, BAD_ACC, BAD_MAG, BAD_DT };
static const char *const BAD_NAMES[] = {"", "gyr", "acc", "mag", "dt"};

static inline int dt_ok(double dt) { return dt > 0.0 && dt <= DBL_MAX; }

/* What is wrong with a sample, checked only when the fast path was left (a NaN is a missing sample, not an
 * error): an infinite gyr/acc/mag value, then a dt that is not positive and finite. */
static int bad_sample(const double *g, const double *a, const double *m, double dt) {
    if (inf3(g)) return BAD_GYR;
    if (inf3(a)) return BAD_ACC;
    if (m && inf3(m)) return BAD_MAG;
    return dt_ok(dt) ? BAD_NONE : BAD_DT;
}

/* Filter state between samples: p, the unnormalised quaternion the last update gave; q = p/|p| (the
 * orientation); inv = 1/|p|²; Rh = |p|² R(q), R(q) the body→earth rotation matrix (row-major), whose entries are
 * quadratic forms of p. The quadratic terms of the filters are taken from Rh·inv: they need the division only,
 * not the square root of the normalisation, which keeps the latency chain from one sample to the next short. */
typedef struct {
    double p[4], q[4], inv, Rh[9];
} State;

static inline void set_state(State *s, const double *p) {
    double p0 = p[0], p1 = p[1], p2 = p[2], p3 = p[3];
    double a = p0 * p0, b = p1 * p1, c = p2 * p2, d = p3 * p3;
    double n2 = (a + b) + (c + d);
    double inv = 1.0 / n2;
    double r = sqrt(n2) * inv;   /* 1/|p|: the square root and the division run side by side */
    s->p[0] = p0; s->p[1] = p1; s->p[2] = p2; s->p[3] = p3;
    s->q[0] = p0 * r; s->q[1] = p1 * r; s->q[2] = p2 * r; s->q[3] = p3 * r;
    s->inv = inv;
    double p01 = p0 * p1, p02 = p0 * p2, p03 = p0 * p3, p12 = p1 * p2, p13 = p1 * p3, p23 = p2 * p3;
    double *R = s->Rh;
    R[0] = (a + b) - (c + d); R[1] = 2.0 * (p12 - p03); R[2] = 2.0 * (p13 + p02);
    R[3] = 2.0 * (p12 + p03); R[4] = (a - b) + (c - d); R[5] = 2.0 * (p23 - p01);
    R[6] = 2.0 * (p13 - p02); R[7] = 2.0 * (p23 + p01); R[8] = (a - b) - (c - d);
}

/* The field reference b = [bx, 0, bz] of the unit magnetometer vector m: h = R(q) m (earth frame),
 * bx = its horizontal magnitude, bz = its vertical component; both times `scale`. */
static inline void field_reference(const State *s, const double *m, double scale, double *bx, double *bz) {
    const double *R = s->Rh;
    double hx = R[0] * m[0] + R[1] * m[1] + R[2] * m[2];     /* |p|² h */
    double hy = R[3] * m[0] + R[4] * m[1] + R[5] * m[2];
    double hz = R[6] * m[0] + R[7] * m[1] + R[8] * m[2];
    double k = scale * s->inv;
    *bx = sqrt(hx * hx + hy * hy) * k;
    *bz = hz * k;
}

/* One Madgwick step from s to the unnormalised next quaternion p:
 * p = q + (½ q ⊗ (ω − b) − β ∇f/‖∇f‖) dt. bscale: 2 (paper) or 1 (x-io).
 * Gyro-bias drift compensation (report §3.6, eqs. 47–49): ω_ε = 2 q* ⊗ ∇f/‖∇f‖, b += ζ ω_ε dt (ζ = 0: off).
 * Returns 0 when acc (or mag, if given) was not usable (zero, NaN or inf), else 1. */
static inline int madgwick_step(const State *st, double *p, double *bias, const double *g, const double *acc,
                                const double *mag, double dt, double beta, double bscale, double zeta) {
    const double *q = st->q, *R = st->Rh;
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3], inv = st->inv;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0, c = 0.0;
    int usable = 1;
    double a[3] = {acc[0], acc[1], acc[2]};
    if (unit3(a)) {
        /* f_g = R(q)ᵀ [0,0,1] − a and J_gᵀ f_g (report eqs. 25–26) */
        double f1 = R[6] * inv - a[0], f2 = R[7] * inv - a[1], f3 = R[8] * inv - a[2];
        s0 = -2.0 * q2 * f1 + 2.0 * q1 * f2;
        s1 = 2.0 * q3 * f1 + 2.0 * q0 * f2 - 4.0 * q1 * f3;
        s2 = -2.0 * q0 * f1 + 2.0 * q3 * f2 - 4.0 * q2 * f3;
        s3 = 2.0 * q1 * f1 + 2.0 * q2 * f2;
        double m[3];
        if (mag) {
            m[0] = mag[0]; m[1] = mag[1]; m[2] = mag[2];
            usable = unit3(m);
        }
        if (mag && usable) {
            /* f_b = R(q)ᵀ b − m with B = 2bx, Z = 2bz in the report (eqs. 29–30); x-io: B = bx, Z = bz */
            double B, Z, h = 0.5 * inv;
            field_reference(st, m, bscale, &B, &Z);
            double e1 = B * (R[0] * h) + Z * (R[6] * h) - m[0];
            double e2 = B * (R[1] * h) + Z * (R[7] * h) - m[1];
            double e3 = B * (R[2] * h) + Z * (R[8] * h) - m[2];
            s0 = (s0 - Z * q2 * e1) + ((-B * q3 + Z * q1) * e2 + B * q2 * e3);
            s1 = (s1 + Z * q3 * e1) + ((B * q2 + Z * q0) * e2 + (B * q3 - 2.0 * Z * q1) * e3);
            s2 = (s2 + (-2.0 * B * q2 - Z * q0) * e1) + ((B * q1 + Z * q3) * e2 + (B * q0 - 2.0 * Z * q2) * e3);
            s3 = (s3 + (-2.0 * B * q3 + Z * q1) * e1) + ((-B * q0 + Z * q2) * e2 + B * q1 * e3);
        }
        double n2 = (s0 * s0 + s1 * s1) + (s2 * s2 + s3 * s3);
        if (n2 > 0.0) {
            double r = sqrt(n2) * (1.0 / n2);   /* 1/‖∇f‖ */
            c = beta * dt * r;
            if (zeta > 0.0) {
                /* ω_ε = 2 q* ⊗ ŝ (vector part): 2 (q0 s_v − s0 q_v − q_v × s_v) */
                double k = 2.0 * zeta * dt * r;
                bias[0] += k * (q0 * s1 - s0 * q1 - (q2 * s3 - q3 * s2));
                bias[1] += k * (q0 * s2 - s0 * q2 - (q3 * s1 - q1 * s3));
                bias[2] += k * (q0 * s3 - s0 * q3 - (q1 * s2 - q2 * s1));
            }
        }
    } else {
        usable = 0;
    }
    double h = 0.5 * dt, gx = g[0] - bias[0], gy = g[1] - bias[1], gz = g[2] - bias[2];
    p[0] = (q0 + h * (-q1 * gx - q2 * gy - q3 * gz)) - c * s0;
    p[1] = (q1 + h * (q0 * gx + q2 * gz - q3 * gy)) - c * s1;
    p[2] = (q2 + h * (q0 * gy - q1 * gz + q3 * gx)) - c * s2;
    p[3] = (q3 + h * (q0 * gz + q1 * gy - q2 * gx)) - c * s3;
    return usable;
}

/* One Mahony step from s to the unnormalised next quaternion p: e = a × v̂ + m × ŵ, integral += Ki e dt,
 * p = q + ½ q ⊗ (ω + Kp e + integral) dt. Returns 0 when acc (or mag, if given) was not usable. */
static inline int mahony_step(const State *st, double *p, double *integral, const double *g, const double *acc,
                              const double *mag, double dt, double kp, double ki) {
    const double *q = st->q, *R = st->Rh;
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3], inv = st->inv;
    double w[3] = {g[0], g[1], g[2]};
    double a[3] = {acc[0], acc[1], acc[2]};
    int usable = 1;
    if (unit3(a)) {
        /* estimated gravity direction in the body frame: R(q)ᵀ [0,0,1] */
        double vx = R[6] * inv, vy = R[7] * inv, vz = R[8] * inv;
        double ex = a[1] * vz - a[2] * vy, ey = a[2] * vx - a[0] * vz, ez = a[0] * vy - a[1] * vx;
        double m[3];
        if (mag) {
            m[0] = mag[0]; m[1] = mag[1]; m[2] = mag[2];
            usable = unit3(m);
        }
        if (mag && usable) {
            double bx, bz;
            field_reference(st, m, 1.0, &bx, &bz);
            /* estimated field direction in the body frame: R(q)ᵀ [bx, 0, bz] */
            double wx = bx * (R[0] * inv) + bz * (R[6] * inv);
            double wy = bx * (R[1] * inv) + bz * (R[7] * inv);
            double wz = bx * (R[2] * inv) + bz * (R[8] * inv);
            ex += m[1] * wz - m[2] * wy; ey += m[2] * wx - m[0] * wz; ez += m[0] * wy - m[1] * wx;
        }
        if (ki > 0.0) {
            integral[0] += ki * ex * dt; integral[1] += ki * ey * dt; integral[2] += ki * ez * dt;
        }
        w[0] += kp * ex; w[1] += kp * ey; w[2] += kp * ez;
    } else {
        usable = 0;
    }
    w[0] += integral[0]; w[1] += integral[1]; w[2] += integral[2];
    double h = 0.5 * dt;
    p[0] = q0 + h * (-q1 * w[0] - q2 * w[1] - q3 * w[2]);
    p[1] = q1 + h * (q0 * w[0] + q2 * w[2] - q3 * w[1]);
    p[2] = q2 + h * (q0 * w[1] - q1 * w[2] + q3 * w[0]);
    p[3] = q3 + h * (q0 * w[2] + q1 * w[1] - q2 * w[0]);
    return usable;
}

/* Shared argument handling of the two recursive filters. */
typedef struct {
    Buf gyr, acc, mag, dt, q0, out, state;
    Py_ssize_t n, dt_stride;   /* dt_stride 0: one dt for every sample */
    double dt_value;
    const double *dt_at;
    int has_mag, has_state;
} FilterArgs;

static void release_args(FilterArgs *f) {
    release(&f->gyr); release(&f->acc); release(&f->mag); release(&f->dt);
    release(&f->q0); release(&f->out); release(&f->state);
}

/* dt: a float (every sample's step) or an (n,) float64 array; state (3,) is required by the filters that keep
 * one (madgwick: gyro bias, mahony: integral); a state of 7 also receives the unnormalised quaternion of the
 * last update in state[3:7], which, given as q0 of the next call, continues the filter exactly. */
static int filter_args(FilterArgs *f, PyObject *gyr, PyObject *acc, PyObject *mag, PyObject *dt, PyObject *q0,
                       PyObject *out, PyObject *state) {
    memset(f, 0, sizeof(*f));
    if (get_array(gyr, &f->gyr, -1, 3, 0, "gyr") < 0) return -1;
    f->n = f->gyr.view.shape[0];
    if (get_array(acc, &f->acc, f->n, 3, 0, "acc") < 0) goto fail;
    f->has_mag = mag != Py_None;
    if (f->has_mag && get_array(mag, &f->mag, f->n, 3, 0, "mag") < 0) goto fail;
    if (PyFloat_Check(dt)) {
        f->dt_value = PyFloat_AS_DOUBLE(dt);
        f->dt_at = &f->dt_value;
    } else {
        if (get_array(dt, &f->dt, f->n, 0, 0, "dt") < 0) goto fail;
        f->dt_at = f->dt.view.buf;
        f->dt_stride = 1;
    }
    if (get_array(q0, &f->q0, 4, 0, 0, "q0") < 0) goto fail;
    if (get_array(out, &f->out, f->n, 4, 1, "out") < 0) goto fail;
    f->has_state = state != NULL;
    if (f->has_state && get_array(state, &f->state, -1, 0, 1, "state") < 0) goto fail;
    if (f->has_state && f->state.view.shape[0] != 3 && f->state.view.shape[0] != 7) {
        PyErr_SetString(PyExc_ValueError, "state: expected float64 of shape (3,) or (7,)");
        goto fail;
    }
    return 0;
fail:
    release_args(f);
    return -1;
}

/* A filter's (3,) state back into the caller's buffer, and with a (7,) buffer the unnormalised quaternion. */
static void save_state(FilterArgs *f, const double v[3], const State *st) {
    double *S = f->state.view.buf;
    S[0] = v[0]; S[1] = v[1]; S[2] = v[2];
    if (f->state.view.shape[0] == 7) memcpy(S + 3, st->p, sizeof st->p);
}

/* The kernels' result: None, or (array name, sample index) of the first bad value. */
static PyObject *bad_result(int bad, Py_ssize_t index) {
    if (bad == BAD_NONE) Py_RETURN_NONE;
    return Py_BuildValue("(sn)", BAD_NAMES[bad], index);
}

#define BAD_DOC \
"Returns None, or (name, i) for the first bad sample i: name 'gyr'/'acc'/'mag' holds an infinite value,\n" \
"'dt' a step that is not positive and finite (checked in that order); NaN is a missing sample, not an error."

PyDoc_STRVAR(madgwick_doc,
"madgwick(gyr, acc, mag, dt, q0, out, beta, xio, zeta, bias) -> None | (name, index)\n\n"
"Madgwick filter (earth frame NWU) over (N,3) float64 arrays; mag may be None (6D). dt s: a float or (N,),\n"
"q0 (4,) initial [w,x,y,z], out (N,4) receives the orientation after each sample. xio: 1 = x-io code.\n"
"zeta rad/s^2: gyro-bias drift gain; bias (3,) rad/s, updated in place; a (7,) state also receives the\n"
"unnormalised quaternion of the last update in [3:7] (q0 of the next call continues exactly).\n" BAD_DOC);

static PyObject *py_madgwick(PyObject *self, PyObject *args) {
    PyObject *gyr, *acc, *mag, *dt, *q0, *out, *state;
    double beta, zeta;
    int xio, bad = BAD_NONE;
    if (!PyArg_ParseTuple(args, "OOOOOOdpdO", &gyr, &acc, &mag, &dt, &q0, &out, &beta, &xio, &zeta, &state))
        return NULL;
    FilterArgs f;
    if (filter_args(&f, gyr, acc, mag, dt, q0, out, state) < 0) return NULL;
    const double *G = f.gyr.view.buf, *A = f.acc.view.buf, *M = f.has_mag ? f.mag.view.buf : NULL;
    const double *T = f.dt_at, *Q0 = f.q0.view.buf;
    double *O = f.out.view.buf, *S = f.state.view.buf;
    double bscale = xio ? 1.0 : 2.0;
    Py_ssize_t i, ts = f.dt_stride;
    Py_BEGIN_ALLOW_THREADS
    State st;
    double bias[3] = {S[0], S[1], S[2]};
    set_state(&st, Q0);
    for (i = 0; i < f.n; i++) {
        const double *g = G + 3 * i, *a = A + 3 * i, *m = M ? M + 3 * i : NULL;
        double dt = T[i * ts], p[4];
        if (dt_ok(dt) && finite3(g)) {
            if (!madgwick_step(&st, p, bias, g, a, m, dt, beta, bscale, zeta) && (bad = bad_sample(g, a, m, dt)))
                break;
            set_state(&st, p);
        } else if ((bad = bad_sample(g, a, m, dt))) {
            break;
        }
        memcpy(O + 4 * i, st.q, sizeof st.q);
    }
    save_state(&f, bias, &st);
    Py_END_ALLOW_THREADS
    release_args(&f);
    return bad_result(bad, i);
}

PyDoc_STRVAR(mahony_doc,
"mahony(gyr, acc, mag, dt, q0, out, kp, ki, integral) -> None | (name, index)\n\n"
"Mahony filter (earth frame NWU); integral (3,) rad/s is the integral term, updated in place\n"
"(start it at zeros or at -gyro bias). Other arguments as madgwick.\n" BAD_DOC);

static PyObject *py_mahony(PyObject *self, PyObject *args) {
    PyObject *gyr, *acc, *mag, *dt, *q0, *out, *state;
    double kp, ki;
    int bad = BAD_NONE;
    if (!PyArg_ParseTuple(args, "OOOOOOddO", &gyr, &acc, &mag, &dt, &q0, &out, &kp, &ki, &state)) return NULL;
    FilterArgs f;
    if (filter_args(&f, gyr, acc, mag, dt, q0, out, state) < 0) return NULL;
    const double *G = f.gyr.view.buf, *A = f.acc.view.buf, *M = f.has_mag ? f.mag.view.buf : NULL;
    const double *T = f.dt_at, *Q0 = f.q0.view.buf;
    double *O = f.out.view.buf, *S = f.state.view.buf;
    Py_ssize_t i, ts = f.dt_stride;
    Py_BEGIN_ALLOW_THREADS
    State st;
    double integral[3] = {S[0], S[1], S[2]};
    set_state(&st, Q0);
    for (i = 0; i < f.n; i++) {
        const double *g = G + 3 * i, *a = A + 3 * i, *m = M ? M + 3 * i : NULL;
        double dt = T[i * ts], p[4];
        if (dt_ok(dt) && finite3(g)) {
            if (!mahony_step(&st, p, integral, g, a, m, dt, kp, ki) && (bad = bad_sample(g, a, m, dt))) break;
            set_state(&st, p);
        } else if ((bad = bad_sample(g, a, m, dt))) {
            break;
        }
        memcpy(O + 4 * i, st.q, sizeof st.q);
    }
    save_state(&f, integral, &st);
    Py_END_ALLOW_THREADS
    release_args(&f);
    return bad_result(bad, i);
}

/* Rotation matrix (rows = earth axes in sensor coordinates) → unit quaternion with w ≥ 0 (Shepperd). */
static void dcm_to_quat(const double R[3][3], double *q) {
    double tr = R[0][0] + R[1][1] + R[2][2];
    if (tr > 0.0) {
        double s = 2.0 * sqrt(1.0 + tr);
        q[0] = 0.25 * s; q[1] = (R[2][1] - R[1][2]) / s; q[2] = (R[0][2] - R[2][0]) / s; q[3] = (R[1][0] - R[0][1]) / s;
    } else if (R[0][0] > R[1][1] && R[0][0] > R[2][2]) {
        double s = 2.0 * sqrt(1.0 + R[0][0] - R[1][1] - R[2][2]);
        q[0] = (R[2][1] - R[1][2]) / s; q[1] = 0.25 * s; q[2] = (R[0][1] + R[1][0]) / s; q[3] = (R[0][2] + R[2][0]) / s;
    } else if (R[1][1] > R[2][2]) {
        double s = 2.0 * sqrt(1.0 + R[1][1] - R[0][0] - R[2][2]);
        q[0] = (R[0][2] - R[2][0]) / s; q[1] = (R[0][1] + R[1][0]) / s; q[2] = 0.25 * s; q[3] = (R[1][2] + R[2][1]) / s;
    } else {
        double s = 2.0 * sqrt(1.0 + R[2][2] - R[0][0] - R[1][1]);
        q[0] = (R[1][0] - R[0][1]) / s; q[1] = (R[0][2] + R[2][0]) / s; q[2] = (R[1][2] + R[2][1]) / s; q[3] = 0.25 * s;
    }
    if (q[0] < 0.0) { q[0] = -q[0]; q[1] = -q[1]; q[2] = -q[2]; q[3] = -q[3]; }
    unit4(q);
}

PyDoc_STRVAR(ecompass_doc,
"ecompass(acc, mag, out, min_acc, max_acc) -> None | (name, index)\n\n"
"Sample-by-sample e-compass (earth frame NED) into out (N,4); returns None, or ('acc' or 'mag', i) for\n"
"the first sample i holding an infinite value.");

static PyObject *py_ecompass(PyObject *self, PyObject *args) {
    PyObject *acc, *mag, *out;
    double lo, hi;
    if (!PyArg_ParseTuple(args, "OOOdd", &acc, &mag, &out, &lo, &hi)) return NULL;
    Buf A = {0}, M = {0}, O = {0};
    if (get_array(acc, &A, -1, 3, 0, "acc") < 0) return NULL;
    Py_ssize_t n = A.view.shape[0], i;
    int bad = BAD_NONE;
    if (get_array(mag, &M, n, 3, 0, "mag") < 0 || get_array(out, &O, n, 4, 1, "out") < 0) {
        release(&A); release(&M);
        return NULL;
    }
    const double *a = A.view.buf, *m = M.view.buf;
    double *o = O.view.buf;
    Py_BEGIN_ALLOW_THREADS
    double q[4] = {NAN, NAN, NAN, NAN};
    for (i = 0; i < n; i++) {
        double d[3] = {-a[3 * i], -a[3 * i + 1], -a[3 * i + 2]};
        double norm = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        const double *mi = m + 3 * i;
        int good = isfinite(norm) && norm >= lo && norm <= hi && norm > 0.0 && finite3(mi);
        if (good) {
            d[0] /= norm; d[1] /= norm; d[2] /= norm;
            double e[3] = {d[1] * mi[2] - d[2] * mi[1], d[2] * mi[0] - d[0] * mi[2], d[0] * mi[1] - d[1] * mi[0]};
            good = unit3(e);
            if (good) {
                double R[3][3] = {{e[1] * d[2] - e[2] * d[1], e[2] * d[0] - e[0] * d[2], e[0] * d[1] - e[1] * d[0]},
                                  {e[0], e[1], e[2]},
                                  {d[0], d[1], d[2]}};
                dcm_to_quat(R, q);
            }
        }
        if (!good && (bad = inf3(a + 3 * i) ? BAD_ACC : inf3(mi) ? BAD_MAG : BAD_NONE)) break;
        memcpy(o + 4 * i, q, sizeof q);
    }
    Py_END_ALLOW_THREADS
    release(&A); release(&M); release(&O);
    return bad_result(bad, i);
}

PyDoc_STRVAR(left_multiply_doc,
"left_multiply(p, quat, out) -> None\n\nout[i] = p ⊗ quat[i] (Hamilton) for a constant p (4,): an earth-frame change.");

static PyObject *py_left_multiply(PyObject *self, PyObject *args) {
    PyObject *p, *quat, *out;
    if (!PyArg_ParseTuple(args, "OOO", &p, &quat, &out)) return NULL;
    Buf P = {0}, Q = {0}, O = {0};
    if (get_array(p, &P, 4, 0, 0, "p") < 0) return NULL;
    if (get_array(quat, &Q, -1, 4, 0, "quat") < 0) { release(&P); return NULL; }
    Py_ssize_t n = Q.view.shape[0];
    if (get_array(out, &O, n, 4, 1, "out") < 0) { release(&P); release(&Q); return NULL; }
    const double *a = P.view.buf, *q = Q.view.buf;
    double *o = O.view.buf;
    double w = a[0], x = a[1], y = a[2], z = a[3];
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *b = q + 4 * i;
        double r0 = w * b[0] - x * b[1] - y * b[2] - z * b[3];
        double r1 = w * b[1] + x * b[0] + y * b[3] - z * b[2];
        double r2 = w * b[2] - x * b[3] + y * b[0] + z * b[1];
        double r3 = w * b[3] + x * b[2] - y * b[1] + z * b[0];
        o[4 * i] = r0; o[4 * i + 1] = r1; o[4 * i + 2] = r2; o[4 * i + 3] = r3;
    }
    Py_END_ALLOW_THREADS
    release(&P); release(&Q); release(&O);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"left_multiply", py_left_multiply, METH_VARARGS, left_multiply_doc},
    {"madgwick", py_madgwick, METH_VARARGS, madgwick_doc},
    {"mahony", py_mahony, METH_VARARGS, mahony_doc},
    {"ecompass", py_ecompass, METH_VARARGS, ecompass_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernels", "Compiled orientation filter loops.", -1, methods};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
