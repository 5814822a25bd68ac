/* Multiplicative (error-state) extended Kalman filter for orientation + gyroscope bias.
 *
 * State: unit quaternion q (body -> NED, Hamilton, [w, x, y, z]) and gyro bias b (rad/s).
 * Error state (6): x = [dtheta, db] with q_true = Exp(dtheta) (x) q (dtheta in the EARTH frame,
 * a "left" / global error) and b_true = b + db.  Markley, "Attitude error representations for Kalman
 * filtering", JGCR 26(2), 2003; Sola, "Quaternion kinematics for the error-state Kalman filter", 2017, §7.
 *
 *   propagation   q <- q (x) Exp((w_m - b) dt),   F = [[I, -R dt], [0, I]],
 *                 Q = diag(gyr_var dt I, bias_var dt I)            (R = R(q), body -> earth)
 *   accelerometer the earth-frame specific force a_e = R a should be g (0, 0, -1) (up, NED); to first order
 *                 its horizontal part is the tilt error: z = (-a_e,y, a_e,x) / g, H = [I2 0 | 0]
 *   magnetometer  heading only: the horizontal part of m_e = R m should point north; z = atan2(-m_e,y, m_e,x),
 *                 H = e_3.  The gain's tilt rows are zeroed (decoupled update, Joseph form), so a magnetic
 *                 disturbance never tilts the estimate directly.
 *   rejection     accelerometer: | |a_lp| - g | > acc_norm_tol or Mahalanobis z_lp' S^-1 z_lp > acc_gate, a_lp
 *                 being a_e low-passed over acc_tau (rotated with every correction); | |a| - g | > acc_shock
 *                 skips a single sample;
 *                 magnetometer: | |m| - |m|_ref | > mag_norm_tol |m|_ref, |dip - dip_ref| > mag_dip_tol or
 *                 z^2 / s > mag_gate (the reference is (re)learned while the tilt variance exceeds mag_dip_tol^2).
 *                 After acc_recovery / mag_recovery seconds without an accepted update
 *                 the filter trusts the measurement again (the magnetometer also adopts the new field as its
 *                 reference) until a measurement passes the checks on its own.
 *   gaps          dt > max_gap: no propagation over the gap, orientation covariance re-initialised and the
 *                 next measurements accepted unconditionally.
 * No Python objects in the loop; the GIL is released while it runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

typedef struct {
    double gyr_var, bias_var, acc_var, mag_var;      /* rad^2/s, (rad/s)^2/s, rad^2, rad^2 */
    double gravity, acc_norm_tol, acc_gate, acc_recovery;
    double mag_norm_tol, mag_dip_tol, mag_gate, mag_recovery, sin_dip_tol;
    double max_gap, init_tilt_var, init_heading_var, init_bias_var, acc_tau, acc_shock;
} Params;

enum { F_ACC = 1, F_MAG = 2, F_ACC_REJECT = 4, F_MAG_REJECT = 8, F_RECOVERY = 16, F_GAP = 32 };

typedef struct {
    double q[4], b[3], P[6][6];
    double t, t_acc_ok, t_mag_ok;     /* running time and the last time each sensor passed its checks */
    double mag_norm, dip_c, dip_s;    /* magnetic reference: |m| (input unit), cos and sin of the dip */
    double acc_lp[3];                 /* low-passed earth-frame specific force (m/s^2) */
    int have_ref, have_lp;
} Filter;

static void quat_normalize(double q[4])
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    double s = (q[0] < 0 ? -1.0 : 1.0) / n;
    for (int i = 0; i < 4; i++) q[i] *= s;
}

/* the unit quaternion of rotation vector v (rad): [cos(|v|/2), sin(|v|/2) v/|v|]. Below |v| = 0.05 rad
 * (2.9 deg per sample: 290 deg/s at 100 Hz) the Taylor series in |v|^2 to the |v|^8 term, whose first
 * omitted term is < 2e-21, stands in for sqrt, sin and cos: the same value to rounding, four times cheaper */
static void quat_exp(const double v[3], double e[4])
{
    double a2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2], c, s;
    if (a2 < 0.0025) {
        c = 1.0 - a2 / 8.0 * (1.0 - a2 / 48.0 * (1.0 - a2 / 120.0 * (1.0 - a2 / 224.0)));
        s = 0.5 * (1.0 - a2 / 24.0 * (1.0 - a2 / 80.0 * (1.0 - a2 / 168.0 * (1.0 - a2 / 288.0))));
    } else {
        double angle = sqrt(a2);
        c = cos(0.5 * angle);
        s = sin(0.5 * angle) / angle;
    }
    e[0] = c;
    e[1] = s * v[0];
    e[2] = s * v[1];
    e[3] = s * v[2];
}

static void quat_mul(const double p[4], const double q[4], double r[4])
{
    double w = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3];
    double x = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2];
    double y = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1];
    double z = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0];
    r[0] = w; r[1] = x; r[2] = y; r[3] = z;
}

static void quat_to_dcm(const double q[4], double R[3][3])
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0][0] = 1 - 2 * (y * y + z * z); R[0][1] = 2 * (x * y - w * z);     R[0][2] = 2 * (x * z + w * y);
    R[1][0] = 2 * (x * y + w * z);     R[1][1] = 1 - 2 * (x * x + z * z); R[1][2] = 2 * (y * z - w * x);
    R[2][0] = 2 * (x * z - w * y);     R[2][1] = 2 * (y * z + w * x);     R[2][2] = 1 - 2 * (x * x + y * y);
}

static void rotate(const double R[3][3], const double v[3], double out[3])
{
    for (int i = 0; i < 3; i++) out[i] = R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2];
}

/* apply the estimated error dx: q <- Exp(dtheta) (x) q, b <- b + db */
static void inject(Filter *f, const double dx[6])
{
    double e[4] = {1.0, 0.5 * dx[0], 0.5 * dx[1], 0.5 * dx[2]}, q[4];  /* small angle; normalised below */
    quat_mul(e, f->q, q);
    memcpy(f->q, q, sizeof q);
    quat_normalize(f->q);
    for (int i = 0; i < 3; i++) f->b[i] += dx[3 + i];
    /* the low-passed specific force was rotated into the earth frame with the old orientation */
    double *v = f->acc_lp, c[3] = {dx[1] * v[2] - dx[2] * v[1], dx[2] * v[0] - dx[0] * v[2], dx[0] * v[1] - dx[1] * v[0]};
    for (int i = 0; i < 3; i++) v[i] += c[i];
}

static void reset_orientation_cov(Filter *f, const Params *p)
{
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 6; j++) f->P[i][j] = f->P[j][i] = 0.0;
    f->P[0][0] = f->P[1][1] = p->init_tilt_var;
    f->P[2][2] = p->init_heading_var;
}

/* R: filled with R(q) of the propagated orientation (the accelerometer update that follows uses it) */
static void propagate(Filter *f, const Params *p, const double gyr[3], double dt, double R[3][3])
{
    double w[3] = {gyr[0] - f->b[0], gyr[1] - f->b[1], gyr[2] - f->b[2]};
    double v[3] = {w[0] * dt, w[1] * dt, w[2] * dt}, e[4], q[4], G[3][3], GC[3][3];
    quat_exp(v, e);
    quat_mul(f->q, e, q);
    memcpy(f->q, q, sizeof q);
    quat_normalize(f->q);
    quat_to_dcm(f->q, R);
    double (*P)[6] = f->P;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) G[i][j] = -R[i][j] * dt;
    /* GC = G C, C = P[3:6, 3:6] */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            GC[i][j] = G[i][0] * P[3][3 + j] + G[i][1] * P[4][3 + j] + G[i][2] * P[5][3 + j];
    /* A' = A + G B' + B G' + GC G' + Qg,  B' = B + GC,  C' = C + Qb  (B = P[0:3, 3:6]) */
    double A[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = i; j < 3; j++) {
            double s = P[i][j];
            for (int k = 0; k < 3; k++)
                s += G[i][k] * P[j][3 + k] + P[i][3 + k] * G[j][k] + GC[i][k] * G[j][k];
            A[i][j] = s;
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            P[i][3 + j] += GC[i][j];
            P[3 + j][i] = P[i][3 + j];
        }
    for (int i = 0; i < 3; i++)
        for (int j = i; j < 3; j++) P[i][j] = P[j][i] = A[i][j];
    for (int i = 0; i < 3; i++) {
        P[i][i] += p->gyr_var * dt;
        P[3 + i][3 + i] += p->bias_var * dt;
    }
}

/* returns the F_* flags of this accelerometer sample; R = R(q) of the current orientation */
static int update_acc(Filter *f, const Params *p, const double acc[3], double dt, const double R[3][3])
{
    double a[3], z[2];
    double raw = sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]);
    if (fabs(raw - p->gravity) > p->acc_shock) return F_ACC_REJECT;  /* a shock: not even low-passed */
    rotate(R, acc, a);
    /* z = (-a_e,y, a_e,x) / g: linear in the linear acceleration, so zero-mean when it averages out
     * (normalising by |a|, or taking the exact angle, would bias the tilt during strong motion) */
    z[0] = -a[1] / p->gravity;
    z[1] = a[0] / p->gravity;
    /* the checks look at the specific force low-passed in the earth frame over acc_tau: motion that averages
     * out passes, sustained linear acceleration does not; choosing samples by their own size would bias */
    const double *c = a;
    if (p->acc_tau > 0.0) {
        double alpha = f->have_lp ? fmin(1.0, dt / p->acc_tau) : 1.0;
        for (int i = 0; i < 3; i++) f->acc_lp[i] += alpha * (a[i] - f->acc_lp[i]);
        f->have_lp = 1;
        c = f->acc_lp;
    }
    double norm = sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]), zc[2] = {-c[1] / p->gravity, c[0] / p->gravity};
    double (*P)[6] = f->P;
    double s00 = P[0][0] + p->acc_var, s01 = P[0][1], s11 = P[1][1] + p->acc_var;
    double det = s00 * s11 - s01 * s01;
    double i00 = s11 / det, i01 = -s01 / det, i11 = s00 / det;
    double d2 = zc[0] * (i00 * zc[0] + i01 * zc[1]) + zc[1] * (i01 * zc[0] + i11 * zc[1]);
    int flags = 0;
    if (fabs(norm - p->gravity) <= p->acc_norm_tol && d2 <= p->acc_gate) {
        f->t_acc_ok = f->t;
    } else if (f->t - f->t_acc_ok >= p->acc_recovery) {
        flags |= F_RECOVERY;
    } else {
        return F_ACC_REJECT;
    }
    /* K = P[:, 0:2] S^-1, dx = K z, P <- P - K P[0:2, :] */
    double K[6][2], dx[6];
    for (int i = 0; i < 6; i++) {
        K[i][0] = P[i][0] * i00 + P[i][1] * i01;
        K[i][1] = P[i][0] * i01 + P[i][1] * i11;
        dx[i] = K[i][0] * z[0] + K[i][1] * z[1];
    }
    double row0[6], row1[6];
    memcpy(row0, P[0], sizeof row0);
    memcpy(row1, P[1], sizeof row1);
    for (int i = 0; i < 6; i++)
        for (int j = i; j < 6; j++) P[i][j] -= K[i][0] * row0[j] + K[i][1] * row1[j];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < i; j++) P[i][j] = P[j][i];
    inject(f, dx);
    return flags | F_ACC;
}

static int update_mag(Filter *f, const Params *p, const double mag[3])
{
    double norm = sqrt(mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]);
    if (!(norm > 0.0) || !isfinite(norm)) return 0;
    double R[3][3], m[3];
    quat_to_dcm(f->q, R);
    rotate(R, mag, m);
    double h = sqrt(m[0] * m[0] + m[1] * m[1]);
    if (h < 1e-6 * norm) return 0;  /* field vertical: no heading information */
    double dip_c = h / norm, dip_s = m[2] / norm;
    double (*P)[6] = f->P;
    if (!f->have_ref || P[0][0] + P[1][1] > p->mag_dip_tol * p->mag_dip_tol) {
        /* (re)learn the reference while the inclination is too uncertain to check the dip against it */
        f->mag_norm = norm;
        f->dip_c = dip_c;
        f->dip_s = dip_s;
        f->have_ref = 1;
    }
    double z = atan2(-m[1], m[0]);
    double s = P[2][2] + p->mag_var;
    int flags = 0;
    /* |dip - dip_ref| <= mag_dip_tol from sin and cos of the difference (no inverse trigonometry) */
    double sin_d = dip_s * f->dip_c - dip_c * f->dip_s, cos_d = dip_c * f->dip_c + dip_s * f->dip_s;
    int dip_ok = p->sin_dip_tol > 1.0 || (cos_d > 0.0 && fabs(sin_d) <= p->sin_dip_tol);
    if (fabs(norm - f->mag_norm) <= p->mag_norm_tol * f->mag_norm && dip_ok && z * z <= p->mag_gate * s) {
        f->t_mag_ok = f->t;
    } else if (f->t - f->t_mag_ok >= p->mag_recovery) {
        f->mag_norm = norm;   /* the field has changed for good: adopt it */
        f->dip_c = dip_c;
        f->dip_s = dip_s;
        flags |= F_RECOVERY;
    } else {
        return F_MAG_REJECT;
    }
    /* decoupled gain: K = P[:, 2] / s with the tilt rows zeroed; Joseph form P - K p' - p K' + s K K' */
    double K[6], col[6], dx[6];
    for (int i = 0; i < 6; i++) col[i] = P[i][2];
    K[0] = K[1] = 0.0;
    for (int i = 2; i < 6; i++) K[i] = col[i] / s;
    for (int i = 0; i < 6; i++) dx[i] = K[i] * z;
    for (int i = 0; i < 6; i++)
        for (int j = i; j < 6; j++) P[i][j] += -K[i] * col[j] - col[i] * K[j] + s * K[i] * K[j];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < i; j++) P[i][j] = P[j][i];
    inject(f, dx);
    return flags | F_MAG;
}

#define BUFFER_OWNER "_ekf.run"
#include "buffers.h"

/* What run() keeps between calls in the caller's ``state`` buffer: a flag, then the filter. */
typedef struct {
    double started;
    Filter f;
} Saved;

static void start_filter(Filter *f, const Params *p, const double q0[4])
{
    memset(f, 0, sizeof *f);
    memcpy(f->q, q0, sizeof f->q);
    quat_normalize(f->q);
    reset_orientation_cov(f, p);
    for (int i = 3; i < 6; i++) f->P[i][i] = p->init_bias_var;
    f->t_acc_ok = f->t_mag_ok = 0.0;
}

/* One sample: propagate over dt (or restart at a gap), then the accelerometer and magnetometer updates. */
static int step(Filter *f, const Params *p, const double *g, const double *a, const double *m, int mag_new,
                double dt)
{
    int fl = 0, have_R = 0;
    double R[3][3];
    if (dt > p->max_gap) {
        reset_orientation_cov(f, p);
        f->t += dt;
        f->t_acc_ok = f->t - p->acc_recovery;
        f->t_mag_ok = f->t - p->mag_recovery;
        fl |= F_GAP;
    } else if (dt > 0.0) {
        if (isfinite(g[0]) && isfinite(g[1]) && isfinite(g[2])) {
            propagate(f, p, g, dt, R);
            have_R = 1;
        }
        f->t += dt;
    }
    if (isfinite(a[0]) && isfinite(a[1]) && isfinite(a[2])) {
        if (!have_R) quat_to_dcm(f->q, R);
        fl |= update_acc(f, p, a, dt, R);
    }
    if (mag_new && isfinite(m[0]) && isfinite(m[1]) && isfinite(m[2])) fl |= update_mag(f, p, m);
    return fl;
}

PyDoc_STRVAR(run_doc,
"run(gyr, acc, mag, mag_new, dt, q0, quat_out, bias_out, flags_out, state, **params) -> None\n\n"
"gyr, acc, mag: (N, 3) float64 (rad/s, m/s^2, any unit; mag held per IMU sample), mag_new: (N,) uint8\n"
"(1 where mag holds a new sample; None: every row does), dt: (N,) float64 s (dt[k]: the step to sample k;\n"
"0: none), q0: (4,) body->NED [w, x, y, z]. Writes quat_out (N, 4) body->NED, bias_out (N, 3) rad/s and\n"
"flags_out (N,) uint8 (None: not written).\n"
"state: None, or a writable float64 buffer of STATE_SIZE items, zeros at first: the filter continues from\n"
"the state a previous call left there (q0 is then not used), so that a recording can be run block by block.\n"
"params (keywords, floats): gyr_var, bias_var, acc_var, mag_var, gravity, acc_norm_tol, acc_gate,\n"
"acc_recovery, mag_norm_tol, mag_dip_tol, mag_gate, mag_recovery, max_gap, init_tilt_var,\n"
"init_heading_var, init_bias_var, acc_tau, acc_shock (SI units, rad).");

#define STATE_SIZE ((Py_ssize_t)((sizeof(Saved) + sizeof(double) - 1) / sizeof(double)))
#define NBUF 10

static PyObject *run(PyObject *self, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"gyr", "acc", "mag", "mag_new", "dt", "q0", "quat_out", "bias_out", "flags_out",
                               "state", "gyr_var", "bias_var", "acc_var", "mag_var", "gravity", "acc_norm_tol",
                               "acc_gate", "acc_recovery", "mag_norm_tol", "mag_dip_tol", "mag_gate",
                               "mag_recovery", "max_gap", "init_tilt_var", "init_heading_var", "init_bias_var",
                               "acc_tau", "acc_shock", NULL};
    PyObject *objs[NBUF];
    Params p;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOOOOOOO$dddddddddddddddddd", keywords, &objs[0],
            &objs[1], &objs[2], &objs[3], &objs[4], &objs[5], &objs[6], &objs[7], &objs[8], &objs[9],
            &p.gyr_var, &p.bias_var, &p.acc_var, &p.mag_var, &p.gravity, &p.acc_norm_tol, &p.acc_gate,
            &p.acc_recovery, &p.mag_norm_tol, &p.mag_dip_tol, &p.mag_gate, &p.mag_recovery, &p.max_gap,
            &p.init_tilt_var, &p.init_heading_var, &p.init_bias_var, &p.acc_tau, &p.acc_shock))
        return NULL;
    Py_buffer b_gyr;
    if (PyObject_GetBuffer(objs[0], &b_gyr, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = b_gyr.len / (3 * (Py_ssize_t)sizeof(double));
    PyBuffer_Release(&b_gyr);
    Py_buffer views[NBUF];
    const char *names[NBUF] = {"gyr", "acc", "mag", "mag_new", "dt", "q0", "quat_out", "bias_out", "flags_out",
                               "state"};
    const char kinds[NBUF] = {'d', 'd', 'd', 'B', 'd', 'd', 'd', 'd', 'B', 'd'};
    const Py_ssize_t counts[NBUF] = {3 * n, 3 * n, 3 * n, n, n, 4, 4 * n, 3 * n, n, STATE_SIZE};
    const int optional[NBUF] = {0, 0, 0, 1, 0, 0, 0, 1, 1, 1};
    int used = get_buffers(NBUF, objs, views, names, kinds, counts, optional, 6), error = used < NBUF;
    if (!error) {
        const double *gyr = views[0].buf, *acc = views[1].buf, *mag = views[2].buf, *dt = views[4].buf;
        const unsigned char *mag_new = views[3].buf;
        double *quat = views[6].buf, *bias = views[7].buf;
        unsigned char *flags = views[8].buf;
        Saved *saved = views[9].buf, local;
        if (!saved) {
            saved = &local;
            saved->started = 0.0;
        }
        p.sin_dip_tol = p.mag_dip_tol >= 1.5707963267948966 ? 2.0 : sin(p.mag_dip_tol);
        Filter *f = &saved->f;
        if (saved->started == 0.0) {
            start_filter(f, &p, views[5].buf);
            saved->started = 1.0;
        }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < n; k++) {
            int fl = step(f, &p, gyr + 3 * k, acc + 3 * k, mag + 3 * k, mag_new ? mag_new[k] : 1, dt[k]);
            memcpy(quat + 4 * k, f->q, sizeof f->q);
            if (bias) memcpy(bias + 3 * k, f->b, sizeof f->b);
            if (flags) flags[k] = (unsigned char)fl;
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < used; i++)
        if (views[i].obj) PyBuffer_Release(&views[i]);
    if (error) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"run", (PyCFunction)(void (*)(void))run, METH_VARARGS | METH_KEYWORDS, run_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_ekf",
    "Error-state EKF (orientation + gyro bias) over whole arrays; see imutool.fusion.ekf.", -1, methods};

PyMODINIT_FUNC PyInit__ekf(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddIntConstant(m, "STATE_SIZE", (long)STATE_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
