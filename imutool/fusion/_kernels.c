/* Batch orientation filters over whole arrays (C99, CPython buffer protocol, no Python objects in the loop).
 *
 * Conventions: quaternions [w, x, y, z] (Hamilton), body→earth. Gyroscope rad/s, accelerometer any unit
 * (specific force: at rest it points up), magnetometer any unit. Every row of the output is the orientation
 * after the update with that row's sample, integrated over dt[i] seconds.
 * NaN handling (per sample): NaN gyro → the orientation is held; NaN or zero acc → gyro only (no
 * correction); NaN or zero mag → 6D correction for that sample.
 *
 * madgwick: Madgwick 2010 report, gradient-descent step; earth frame NWU (gravity reference +z, field in the
 *           x-z plane). xio=1 reproduces the x-io C code, whose _2bx/_2bz variables hold bx/bz.
 * mahony:   Mahony et al. 2008 explicit complementary filter (Kp, Ki integral of the error); earth frame NWU.
 * ecompass: DCM rows (north, east, down) from acc and mag, sample by sample; earth frame NED; samples whose
 *           |acc| leaves [min_acc, max_acc] (acc units) hold the last good orientation (NaN before the first).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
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

/* Earth-frame field h = R(q) m, reduced to the reference b = [bx, 0, bz] (bx = horizontal magnitude). */
static inline void field_reference(const double *q, const double *m, double *bx, double *bz) {
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3];
    double hx = m[0] * (1.0 - 2.0 * (q2 * q2 + q3 * q3)) + 2.0 * m[1] * (q1 * q2 - q0 * q3)
              + 2.0 * m[2] * (q1 * q3 + q0 * q2);
    double hy = 2.0 * m[0] * (q1 * q2 + q0 * q3) + m[1] * (1.0 - 2.0 * (q1 * q1 + q3 * q3))
              + 2.0 * m[2] * (q2 * q3 - q0 * q1);
    *bz = 2.0 * m[0] * (q1 * q3 - q0 * q2) + 2.0 * m[1] * (q2 * q3 + q0 * q1)
        + m[2] * (1.0 - 2.0 * (q1 * q1 + q2 * q2));
    *bx = sqrt(hx * hx + hy * hy);
}

/* One Madgwick step: q ← q + (½ q ⊗ (ω − b) − β ∇f/‖∇f‖) dt, normalised. bscale: 2 (paper) or 1 (x-io).
 * Gyro-bias drift compensation (report §3.6, eqs. 47–49): ω_ε = 2 q* ⊗ ∇f/‖∇f‖, b += ζ ω_ε dt (ζ = 0: off). */
static inline void madgwick_step(double *q, double *bias, const double *g, const double *acc, const double *mag,
                                 double dt, double beta, double bscale, double zeta) {
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3];
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int corrected = 0;
    double a[3] = {acc[0], acc[1], acc[2]};
    if (unit3(a)) {
        /* f_g = R(q)ᵀ [0,0,1] − a and J_gᵀ f_g (report eqs. 25–26) */
        double f1 = 2.0 * (q1 * q3 - q0 * q2) - a[0];
        double f2 = 2.0 * (q0 * q1 + q2 * q3) - a[1];
        double f3 = 1.0 - 2.0 * (q1 * q1 + q2 * q2) - a[2];
        s0 = -2.0 * q2 * f1 + 2.0 * q1 * f2;
        s1 = 2.0 * q3 * f1 + 2.0 * q0 * f2 - 4.0 * q1 * f3;
        s2 = -2.0 * q0 * f1 + 2.0 * q3 * f2 - 4.0 * q2 * f3;
        s3 = 2.0 * q1 * f1 + 2.0 * q2 * f2;
        double m[3];
        if (mag) { m[0] = mag[0]; m[1] = mag[1]; m[2] = mag[2]; }
        if (mag && unit3(m)) {
            /* f_b = R(q)ᵀ b − m with B = 2bx, Z = 2bz in the report (eqs. 29–30); x-io: B = bx, Z = bz */
            double bx, bz;
            field_reference(q, m, &bx, &bz);
            double B = bscale * bx, Z = bscale * bz;
            double e1 = B * (0.5 - q2 * q2 - q3 * q3) + Z * (q1 * q3 - q0 * q2) - m[0];
            double e2 = B * (q1 * q2 - q0 * q3) + Z * (q0 * q1 + q2 * q3) - m[1];
            double e3 = B * (q0 * q2 + q1 * q3) + Z * (0.5 - q1 * q1 - q2 * q2) - m[2];
            s0 += -Z * q2 * e1 + (-B * q3 + Z * q1) * e2 + B * q2 * e3;
            s1 += Z * q3 * e1 + (B * q2 + Z * q0) * e2 + (B * q3 - 2.0 * Z * q1) * e3;
            s2 += (-2.0 * B * q2 - Z * q0) * e1 + (B * q1 + Z * q3) * e2 + (B * q0 - 2.0 * Z * q2) * e3;
            s3 += (-2.0 * B * q3 + Z * q1) * e1 + (-B * q0 + Z * q2) * e2 + B * q1 * e3;
        }
        double n2 = s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3;
        if (n2 > 0.0) {
            double r = 1.0 / sqrt(n2);
            s0 *= r; s1 *= r; s2 *= r; s3 *= r;
            corrected = 1;
        }
    }
    if (corrected && zeta > 0.0) {
        /* ω_ε = 2 q* ⊗ ŝ (vector part): 2 (q0 s_v − s0 q_v − q_v × s_v) */
        double k = 2.0 * zeta * dt;
        bias[0] += k * (q0 * s1 - s0 * q1 - (q2 * s3 - q3 * s2));
        bias[1] += k * (q0 * s2 - s0 * q2 - (q3 * s1 - q1 * s3));
        bias[2] += k * (q0 * s3 - s0 * q3 - (q1 * s2 - q2 * s1));
    }
    double gx = g[0] - bias[0], gy = g[1] - bias[1], gz = g[2] - bias[2];
    double d0 = 0.5 * (-q1 * gx - q2 * gy - q3 * gz) - beta * s0;
    double d1 = 0.5 * (q0 * gx + q2 * gz - q3 * gy) - beta * s1;
    double d2 = 0.5 * (q0 * gy - q1 * gz + q3 * gx) - beta * s2;
    double d3 = 0.5 * (q0 * gz + q1 * gy - q2 * gx) - beta * s3;
    q[0] = q0 + d0 * dt; q[1] = q1 + d1 * dt; q[2] = q2 + d2 * dt; q[3] = q3 + d3 * dt;
    unit4(q);
}

/* One Mahony step: e = a × v̂ + m × ŵ, integral += Ki e dt, q ← q + ½ q ⊗ (ω + Kp e + integral) dt. */
static inline void mahony_step(double *q, double *integral, const double *g, const double *acc,
                               const double *mag, double dt, double kp, double ki) {
    double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3];
    double w[3] = {g[0], g[1], g[2]};
    double a[3] = {acc[0], acc[1], acc[2]};
    if (unit3(a)) {
        /* estimated gravity direction in the body frame: R(q)ᵀ [0,0,1] */
        double vx = 2.0 * (q1 * q3 - q0 * q2), vy = 2.0 * (q0 * q1 + q2 * q3), vz = 1.0 - 2.0 * (q1 * q1 + q2 * q2);
        double ex = a[1] * vz - a[2] * vy, ey = a[2] * vx - a[0] * vz, ez = a[0] * vy - a[1] * vx;
        double m[3];
        if (mag) { m[0] = mag[0]; m[1] = mag[1]; m[2] = mag[2]; }
        if (mag && unit3(m)) {
            double bx, bz;
            field_reference(q, m, &bx, &bz);
            /* estimated field direction in the body frame: R(q)ᵀ [bx, 0, bz] */
            double wx = bx * (1.0 - 2.0 * (q2 * q2 + q3 * q3)) + 2.0 * bz * (q1 * q3 - q0 * q2);
            double wy = 2.0 * bx * (q1 * q2 - q0 * q3) + 2.0 * bz * (q0 * q1 + q2 * q3);
            double wz = 2.0 * bx * (q0 * q2 + q1 * q3) + bz * (1.0 - 2.0 * (q1 * q1 + q2 * q2));
            ex += m[1] * wz - m[2] * wy; ey += m[2] * wx - m[0] * wz; ez += m[0] * wy - m[1] * wx;
        }
        if (ki > 0.0) {
            integral[0] += ki * ex * dt; integral[1] += ki * ey * dt; integral[2] += ki * ez * dt;
        }
        w[0] += kp * ex; w[1] += kp * ey; w[2] += kp * ez;
    }
    w[0] += integral[0]; w[1] += integral[1]; w[2] += integral[2];
    double h = 0.5 * dt;
    q[0] = q0 + h * (-q1 * w[0] - q2 * w[1] - q3 * w[2]);
    q[1] = q1 + h * (q0 * w[0] + q2 * w[2] - q3 * w[1]);
    q[2] = q2 + h * (q0 * w[1] - q1 * w[2] + q3 * w[0]);
    q[3] = q3 + h * (q0 * w[2] + q1 * w[1] - q2 * w[0]);
    unit4(q);
}

/* Shared argument handling of the two recursive filters. */
typedef struct {
    Buf gyr, acc, mag, dt, q0, out, state;
    Py_ssize_t n;
    int has_mag, has_state;
} FilterArgs;

static void release_args(FilterArgs *f) {
    release(&f->gyr); release(&f->acc); release(&f->mag); release(&f->dt);
    release(&f->q0); release(&f->out); release(&f->state);
}

/* state (3,) is required by the filters that keep one (madgwick: gyro bias, mahony: integral). */
static int filter_args(FilterArgs *f, PyObject *gyr, PyObject *acc, PyObject *mag, PyObject *dt, PyObject *q0,
                       PyObject *out, PyObject *state) {
    memset(f, 0, sizeof(*f));
    if (get_array(gyr, &f->gyr, -1, 3, 0, "gyr") < 0) return -1;
    f->n = f->gyr.view.shape[0];
    if (get_array(acc, &f->acc, f->n, 3, 0, "acc") < 0) goto fail;
    f->has_mag = mag != Py_None;
    if (f->has_mag && get_array(mag, &f->mag, f->n, 3, 0, "mag") < 0) goto fail;
    if (get_array(dt, &f->dt, f->n, 0, 0, "dt") < 0) goto fail;
    if (get_array(q0, &f->q0, 4, 0, 0, "q0") < 0) goto fail;
    if (get_array(out, &f->out, f->n, 4, 1, "out") < 0) goto fail;
    f->has_state = state != NULL;
    if (f->has_state && get_array(state, &f->state, 3, 0, 1, "state") < 0) goto fail;
    return 0;
fail:
    release_args(f);
    return -1;
}

PyDoc_STRVAR(madgwick_doc,
"madgwick(gyr, acc, mag, dt, q0, out, beta, xio, zeta, bias) -> None\n\n"
"Madgwick filter (earth frame NWU) over (N,3) float64 arrays; mag may be None (6D). dt (N,) s,\n"
"q0 (4,) initial [w,x,y,z], out (N,4) receives the orientation after each sample. xio: 1 = x-io code.\n"
"zeta rad/s^2: gyro-bias drift gain; bias (3,) rad/s, updated in place.");

static PyObject *py_madgwick(PyObject *self, PyObject *args) {
    PyObject *gyr, *acc, *mag, *dt, *q0, *out, *state;
    double beta, zeta;
    int xio;
    if (!PyArg_ParseTuple(args, "OOOOOOdpdO", &gyr, &acc, &mag, &dt, &q0, &out, &beta, &xio, &zeta, &state))
        return NULL;
    FilterArgs f;
    if (filter_args(&f, gyr, acc, mag, dt, q0, out, state) < 0) return NULL;
    const double *G = f.gyr.view.buf, *A = f.acc.view.buf, *M = f.has_mag ? f.mag.view.buf : NULL;
    const double *T = f.dt.view.buf, *Q0 = f.q0.view.buf;
    double *O = f.out.view.buf, *S = f.state.view.buf;
    double bscale = xio ? 1.0 : 2.0;
    Py_BEGIN_ALLOW_THREADS
    double q[4] = {Q0[0], Q0[1], Q0[2], Q0[3]};
    double bias[3] = {S[0], S[1], S[2]};
    unit4(q);
    for (Py_ssize_t i = 0; i < f.n; i++) {
        const double *g = G + 3 * i;
        if (finite3(g)) madgwick_step(q, bias, g, A + 3 * i, M ? M + 3 * i : NULL, T[i], beta, bscale, zeta);
        memcpy(O + 4 * i, q, sizeof q);
    }
    S[0] = bias[0]; S[1] = bias[1]; S[2] = bias[2];
    Py_END_ALLOW_THREADS
    release_args(&f);
    Py_RETURN_NONE;
}

PyDoc_STRVAR(mahony_doc,
"mahony(gyr, acc, mag, dt, q0, out, kp, ki, integral) -> None\n\n"
"Mahony filter (earth frame NWU); integral (3,) rad/s is the integral term, updated in place\n"
"(start it at zeros or at -gyro bias). Other arguments as madgwick.");

static PyObject *py_mahony(PyObject *self, PyObject *args) {
    PyObject *gyr, *acc, *mag, *dt, *q0, *out, *state;
    double kp, ki;
    if (!PyArg_ParseTuple(args, "OOOOOOddO", &gyr, &acc, &mag, &dt, &q0, &out, &kp, &ki, &state)) return NULL;
    FilterArgs f;
    if (filter_args(&f, gyr, acc, mag, dt, q0, out, state) < 0) return NULL;
    const double *G = f.gyr.view.buf, *A = f.acc.view.buf, *M = f.has_mag ? f.mag.view.buf : NULL;
    const double *T = f.dt.view.buf, *Q0 = f.q0.view.buf;
    double *O = f.out.view.buf, *S = f.state.view.buf;
    Py_BEGIN_ALLOW_THREADS
    double q[4] = {Q0[0], Q0[1], Q0[2], Q0[3]};
    double integral[3] = {S[0], S[1], S[2]};
    unit4(q);
    for (Py_ssize_t i = 0; i < f.n; i++) {
        const double *g = G + 3 * i;
        if (finite3(g)) mahony_step(q, integral, g, A + 3 * i, M ? M + 3 * i : NULL, T[i], kp, ki);
        memcpy(O + 4 * i, q, sizeof q);
    }
    S[0] = integral[0]; S[1] = integral[1]; S[2] = integral[2];
    Py_END_ALLOW_THREADS
    release_args(&f);
    Py_RETURN_NONE;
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
"ecompass(acc, mag, out, min_acc, max_acc) -> int\n\n"
"Sample-by-sample e-compass (earth frame NED) into out (N,4); returns the number of held samples.");

static PyObject *py_ecompass(PyObject *self, PyObject *args) {
    PyObject *acc, *mag, *out;
    double lo, hi;
    if (!PyArg_ParseTuple(args, "OOOdd", &acc, &mag, &out, &lo, &hi)) return NULL;
    Buf A = {0}, M = {0}, O = {0};
    if (get_array(acc, &A, -1, 3, 0, "acc") < 0) return NULL;
    Py_ssize_t n = A.view.shape[0], held = 0;
    if (get_array(mag, &M, n, 3, 0, "mag") < 0 || get_array(out, &O, n, 4, 1, "out") < 0) {
        release(&A); release(&M);
        return NULL;
    }
    const double *a = A.view.buf, *m = M.view.buf;
    double *o = O.view.buf;
    Py_BEGIN_ALLOW_THREADS
    double q[4] = {NAN, NAN, NAN, NAN};
    for (Py_ssize_t i = 0; i < n; i++) {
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
        held += !good;
        memcpy(o + 4 * i, q, sizeof q);
    }
    Py_END_ALLOW_THREADS
    release(&A); release(&M); release(&O);
    return PyLong_FromSsize_t(held);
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
