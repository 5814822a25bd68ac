/* mekf: multiplicative EKF for orientation with gyroscope bias, magnetometer (hard-iron) bias and the local
 * magnetic field as states; rest detection; a forward and a backward (time-reversed) pass for smoothing.
 *
 * Nominal state: q (body -> NED, Hamilton [w, x, y, z]), b (gyro bias, rad/s, body), c (magnetometer bias,
 * field unit, body), field (h, v): the local field in NED is (h, 0, v) -- north by definition.
 * Error state (11): x = [dtheta (earth frame, q_true = Exp(dtheta) (x) q), db (3), dc (3), dh, dv].
 * Markley 2003 (multiplicative error), Sola 2017 §7 (error-state EKF), Troni & Whitcomb 2013 (magnetometer
 * bias observable from rotation measured by the gyroscope), PX4 EKF2 / ArduPilot EKF3 (body-frame field
 * offsets as filter states).
 *
 *   propagation   q <- q (x) Exp(s (w - b) dt)  (s = +1 forward, -1 backward),  F[0:3, 3:6] = -s R dt,
 *                 Q = diag(orient_psd dt I3, bias_psd dt I3, cbias_psd dt I3, field_psd dt I2); orient_psd is
 *                 the gyro's noise with its unmodelled errors, set so that the tilt gain has the time constant
 *                 tau_acc: orient_psd = acc_psd / tau_acc^2 (steady state of a random walk measured in white
 *                 noise: K = sqrt(q / r) = 1 / tau); at rest (below) the unmodelled errors vanish with the
 *                 rate and orient_psd is the gyro's white noise gyr_psd
 *   accelerometer z = (-a_lp,y, a_lp,x) / g with a_lp the earth-frame specific force R a low-passed over
 *                 acc_tau (linear acceleration that averages out cancels; gravity is constant in the earth
 *                 frame, so the low pass does not lag the tilt), H = [I2 0], variance acc_psd / dt per sample
 *                 (a density: the information per second does not depend on the rate); skipped while
 *                 | |a_lp| - g | > acc_norm_tol, trusted again after acc_recovery s
 *   magnetometer  z = m - (R' m_e + c),  H = [R' [m_e]x, 0, I3, R' e1, R' e3], variance mag_psd h^2 / dt per
 *                 axis (mag_psd a heading density^2, h the horizontal field); the gain's tilt rows are
 *                 zeroed (Joseph form): the field never tilts the estimate. The first sample sets the field
 *                 states (variance init_field_var: that sample may be disturbed), their errors and the
 *                 heading's correlated through the bias prior (init_cbias_var).
 *   rest          |w_lp - b| < rest_gyr and |a - a_lp| < rest_acc for rest_time: z = w - b, H = [0 I3 0],
 *                 variance max(gyr_psd / dt, observed variance of w)
 *   disturbance   the bias-corrected field m - c is checked against the field states: its norm, its dip and
 *                 its heading (agreement with the gyro-propagated orientation), each with a tolerance widened
 *                 by the current uncertainty; a sample that fails, or any sample while more than a quarter of
 *                 the recent ones failed, is skipped. When more than half are skipped (the fraction low-passed
 *                 over mag_recovery s) the magnetometer bias (and field) covariance is re-opened to
 *                 reopen_cbias_var: a body-fixed offset (a magnet, an uncalibrated sensor) is learnt from
 *                 rotation while the gyroscope keeps the heading, which is never adopted from the disturbed
 *                 field (its error variance is kept small; the innovation goes to the bias states).
 *   smoothing     run() with direction = -1 runs the same model backward in time from reverse(): the forward's
 *                 final gyro bias, the magnetometer bias and field restarted from their priors (a magnet
 *                 attached at one instant is there from the backward pass's start and its disappearance is
 *                 caught by the same checks), the orientation covariance re-opened; combine() weights the
 *                 two estimates by their covariances (two-filter smoother, Fraser & Potter 1969).
 * The GIL is released in the loops; the filter lives in a caller buffer between calls (block by block).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define NX 11

typedef struct {
    double orient_psd, gyr_psd, bias_psd, cbias_psd, field_psd;  /* rad^2/s, rad^2/s, rad^2/s^3, unit^2/s x2 */
    double acc_psd, mag_psd;                              /* rad^2 s: tilt and heading noise densities^2 */
    double gravity, acc_tau, acc_norm_tol, acc_recovery;
    double mag_norm_tol, mag_dip_tol, mag_heading_tol, mag_recovery;
    double rest_tau, rest_gyr, rest_acc, rest_time, rest_turn;
    double max_gap, init_tilt_var, init_heading_var, init_bias_var, init_cbias_var, reopen_cbias_var,
           init_field_var, mag_track;
    double direction;                                     /* +1 forward in time, -1 backward */
} Params;

enum { F_ACC = 1, F_MAG = 2, F_ACC_REJECT = 4, F_MAG_REJECT = 8, F_RECOVERY = 16, F_GAP = 32, F_REST = 64 };

typedef struct {
    double q[4], b[3], c[3], h, v;
    double P[NX][NX];
    double t, t_acc_ok, t_still;             /* running time; last accepted acc; start of stillness */
    double disturbed;                        /* fraction of magnetometer samples skipped, low-passed */
    double acc_lp[3];                        /* earth-frame specific force, low-passed over acc_tau */
    double gyr_lp[3], accb_lp[3], gyr_dev;   /* rest detection: body-frame low passes, gyro variance */
    double acc_dev, acc0[3], turn[3];        /* ... acc variance; the low-passed force at the start of the
                                                still window and the gyro's turn since then (rad, body) */
    double tracked[3], tracked_age;          /* m - c in the body frame, rotated with the gyro; s of
                                                accepted samples behind it */
    double have_field, have_lp, have_rest, still, have_tracked;
} Filter;

static void quat_normalize(double q[4])
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; i++) q[i] /= n;
}

static void quat_exp(const double v[3], double e[4])
{
    double a2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2], c, s;
    if (a2 < 0.0025) {   /* Taylor series to |v|^8: the same value to rounding, cheaper than sqrt/sin/cos */
        c = 1.0 - a2 / 8.0 * (1.0 - a2 / 48.0 * (1.0 - a2 / 120.0 * (1.0 - a2 / 224.0)));
        s = 0.5 * (1.0 - a2 / 24.0 * (1.0 - a2 / 80.0 * (1.0 - a2 / 168.0 * (1.0 - a2 / 288.0))));
    } else {
        double angle = sqrt(a2);
        c = cos(0.5 * angle);
        s = sin(0.5 * angle) / angle;
    }
    e[0] = c; e[1] = s * v[0]; e[2] = s * v[1]; e[3] = s * v[2];
}

static void quat_mul(const double p[4], const double q[4], double r[4])
{
    r[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3];
    r[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2];
    r[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1];
    r[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0];
}

static void quat_to_dcm(const double q[4], double R[3][3])
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0][0] = 1 - 2 * (y * y + z * z); R[0][1] = 2 * (x * y - w * z);     R[0][2] = 2 * (x * z + w * y);
    R[1][0] = 2 * (x * y + w * z);     R[1][1] = 1 - 2 * (x * x + z * z); R[1][2] = 2 * (y * z - w * x);
    R[2][0] = 2 * (x * z - w * y);     R[2][1] = 2 * (y * z + w * x);     R[2][2] = 1 - 2 * (x * x + y * y);
}

static int finite3(const double v[3]) { return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]); }

/* One scalar measurement z = h x + noise (variance r), h sparse (its nnz entries hv at columns idx), folded
 * into the accumulated correction dx (sequential processing: z is taken net of what dx already explains).
 * mask: bit i set = state i gets no correction (the gain's row i is zeroed). The Joseph form of such a gain,
 * P - K Ph' - Ph K' + s K K', is P - Ph Ph' / s except where both rows are masked (there P is unchanged). */
static void scalar_update(double P[NX][NX], double dx[NX], const int *idx, const double *hv, int nnz, double z,
                          double r, unsigned mask)
{
    double Ph[NX], g[NX], s = r;
    for (int i = 0; i < NX; i++) {   /* only the upper triangle is current (mirrored once per sample) */
        double acc = 0.0;
        for (int k = 0; k < nnz; k++) acc += (i <= idx[k] ? P[i][idx[k]] : P[idx[k]][i]) * hv[k];
        Ph[i] = acc;
    }
    for (int k = 0; k < nnz; k++) {
        s += hv[k] * Ph[idx[k]];
        z -= hv[k] * dx[idx[k]];
    }
    double inv = 1.0 / s;
    for (int i = 0; i < NX; i++) g[i] = Ph[i] * inv;
    for (int i = 0; i < NX; i++) {
        double a = Ph[i];
        if ((mask >> i) & 1u) {
            for (int j = i; j < NX; j++)
                if (!((mask >> j) & 1u)) P[i][j] -= a * g[j];
        } else {
            for (int j = i; j < NX; j++) P[i][j] -= a * g[j];
            dx[i] += g[i] * z;
        }
    }
}

/* The tilt measurement z = (dtheta_x, dtheta_y) + noise (variance r each) in one 2-D update: the same as two
 * sequential scalar updates, one pass over P. Reads and writes the upper triangle only. */
static void tilt_update(double P[NX][NX], double dx[NX], double z0, double z1, double r)
{
    double a[NX], b[NX];   /* columns 0 and 1 of P */
    a[0] = P[0][0]; b[0] = P[0][1]; b[1] = P[1][1]; a[1] = P[0][1];
    for (int i = 2; i < NX; i++) {
        a[i] = P[0][i];
        b[i] = P[1][i];
    }
    double s00 = a[0] + r, s01 = a[1], s11 = b[1] + r, det = s00 * s11 - s01 * s01;
    double i00 = s11 / det, i01 = -s01 / det, i11 = s00 / det;
    z0 -= dx[0];
    z1 -= dx[1];
    double k0[NX], k1[NX];
    for (int i = 0; i < NX; i++) {
        k0[i] = a[i] * i00 + b[i] * i01;
        k1[i] = a[i] * i01 + b[i] * i11;
        dx[i] += k0[i] * z0 + k1[i] * z1;
    }
    for (int i = 0; i < NX; i++)
        for (int j = i; j < NX; j++) P[i][j] -= k0[i] * a[j] + k1[i] * b[j];
}

/* the lower triangle from the upper one, after the scalar updates of a sample */
static void mirror(double P[NX][NX])
{
    for (int i = 0; i < NX; i++)
        for (int j = i + 1; j < NX; j++) P[j][i] = P[i][j];
}

/* apply the estimated error: q <- Exp(dtheta) (x) q and the additive states */
static void inject(Filter *f, const double dx[NX])
{
    double e[4] = {1.0, 0.5 * dx[0], 0.5 * dx[1], 0.5 * dx[2]}, q[4];
    quat_mul(e, f->q, q);
    memcpy(f->q, q, sizeof q);
    quat_normalize(f->q);
    for (int i = 0; i < 3; i++) {
        f->b[i] += dx[3 + i];
        f->c[i] += dx[6 + i];
    }
    double ref = sqrt(f->h * f->h + f->v * f->v);
    f->h += dx[9];
    f->v += dx[10];
    if (f->h < 0.1 * ref) f->h = 0.1 * ref;   /* the field keeps pointing north (h > 0): no flipped solution */
    double *a = f->acc_lp;
    double c[3] = {dx[1] * a[2] - dx[2] * a[1], dx[2] * a[0] - dx[0] * a[2], dx[0] * a[1] - dx[1] * a[0]};
    for (int i = 0; i < 3; i++) a[i] += c[i];   /* the low pass was rotated with the old orientation */
}

static void reset_orientation_cov(Filter *f, const Params *p)
{
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < NX; j++) f->P[i][j] = f->P[j][i] = 0.0;
    f->P[0][0] = f->P[1][1] = p->init_tilt_var;
    f->P[2][2] = p->init_heading_var;
}

/* (re-)open the magnetometer bias to the variance var and the field states to init_field_var: at the start,
 * or when a body-fixed offset may have appeared (a magnet) or the sensor turns out uncalibrated */
static void reset_cbias_cov(Filter *f, const Params *p, double var)
{
    for (int i = 6; i < NX; i++)
        for (int j = 0; j < NX; j++) f->P[i][j] = f->P[j][i] = 0.0;
    for (int i = 6; i < 9; i++) f->P[i][i] = var;
    f->P[9][9] = f->P[10][10] = p->init_field_var;
}

static void propagate(Filter *f, const Params *p, const double gyr[3], double dt)
{
    double s = p->direction, w[3] = {s * (gyr[0] - f->b[0]) * dt, s * (gyr[1] - f->b[1]) * dt,
                                     s * (gyr[2] - f->b[2]) * dt}, e[4], q[4], R[3][3], G[3][3], FP[3][NX];
    quat_exp(w, e);
    quat_mul(f->q, e, q);
    memcpy(f->q, q, sizeof q);
    quat_normalize(f->q);
    quat_to_dcm(f->q, R);
    if (f->have_tracked != 0.0) {   /* an earth-fixed vector seen from the turned body: R(e)' v */
        double E[3][3], *v = f->tracked, t[3];
        quat_to_dcm(e, E);
        for (int i = 0; i < 3; i++) t[i] = E[0][i] * v[0] + E[1][i] * v[1] + E[2][i] * v[2];
        memcpy(v, t, sizeof t);
    }
    double (*P)[NX] = f->P;
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) G[i][j] = -s * R[i][j] * dt;
    /* F = I + [[0, G, 0], [0, 0, 0], ...]: rows 0:3 of F P, then (F P F')[0:3, 0:3] = FP[:, 0:3] + FP[:, 3:6] G' */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < NX; j++)
            FP[i][j] = P[i][j] + G[i][0] * P[3][j] + G[i][1] * P[4][j] + G[i][2] * P[5][j];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            P[i][j] = FP[i][j] + FP[i][3] * G[j][0] + FP[i][4] * G[j][1] + FP[i][5] * G[j][2];
    for (int i = 0; i < 3; i++)
        for (int j = 3; j < NX; j++) P[i][j] = P[j][i] = FP[i][j];
    /* at rest the gyro's unmodelled errors (scale, misalignment times the rate; the tilt-set orient_psd)
     * vanish: the orientation walks only by the gyro's white noise */
    double q_orient = f->still != 0.0 ? p->gyr_psd : p->orient_psd;
    for (int i = 0; i < 3; i++) {
        P[i][i] += q_orient * dt;
        P[3 + i][3 + i] += p->bias_psd * dt;
        P[6 + i][6 + i] += p->cbias_psd * dt;
    }
    P[9][9] += p->field_psd * dt;
    P[10][10] += p->field_psd * dt;
}

static int update_acc(Filter *f, const Params *p, const double acc[3], double dt, double dx[NX])
{
    double R[3][3], a[3];
    quat_to_dcm(f->q, R);
    for (int i = 0; i < 3; i++) a[i] = R[i][0] * acc[0] + R[i][1] * acc[1] + R[i][2] * acc[2];
    const double *lp = a;
    if (p->acc_tau > 0.0) {   /* the check looks at the low-passed force: motion that averages out passes */
        double alpha = f->have_lp != 0.0 ? fmin(1.0, dt / p->acc_tau) : 1.0;
        for (int i = 0; i < 3; i++) f->acc_lp[i] += alpha * (a[i] - f->acc_lp[i]);
        f->have_lp = 1.0;
        lp = f->acc_lp;
    }
    double norm = sqrt(lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]);
    int flags = 0;
    if (fabs(norm - p->gravity) <= p->acc_norm_tol) {
        f->t_acc_ok = f->t;
    } else if (fabs(f->t - f->t_acc_ok) >= p->acc_recovery) {
        flags |= F_RECOVERY;
    } else {
        return F_ACC_REJECT;
    }
    tilt_update(f->P, dx, -lp[1] / p->gravity, lp[0] / p->gravity, p->acc_psd / (dt > 0.0 ? dt : 1e-3));
    return flags | F_ACC;
}

/* the field states from one sample m with the current orientation and bias (first sample, or the tilt too
 * uncertain to know the dip) */
static void learn_field(Filter *f, const double m[3])
{
    double R[3][3], d[3] = {m[0] - f->c[0], m[1] - f->c[1], m[2] - f->c[2]}, e[3];
    quat_to_dcm(f->q, R);
    for (int i = 0; i < 3; i++) e[i] = R[i][0] * d[0] + R[i][1] * d[1] + R[i][2] * d[2];
    f->h = sqrt(e[0] * e[0] + e[1] * e[1]);
    f->v = e[2];
    f->have_field = 1.0;
}

/* |angle| <= limit for the angle of (cos, sin) = (c, s) on the unit circle, limit >= 0 in rad */
static int within(double s, double c, double limit)
{
    if (limit >= 3.141592653589793) return 1;
    if (limit >= 1.0) return limit >= 1.5707963267948966 ? c >= cos(limit) : c > 0.0 && fabs(s) <= sin(limit);
    double l2 = limit * limit;   /* sin by its series to the 7th power: < 3e-6 off below 1 rad, no libm */
    return c > 0.0 && fabs(s) <= limit * (1.0 - l2 / 6.0 * (1.0 - l2 / 20.0 * (1.0 - l2 / 42.0)));
}

static int update_mag(Filter *f, const Params *p, const double m[3], double dt, double dx[NX])
{
    double (*P)[NX] = f->P;
    if (f->have_field == 0.0) learn_field(f, m);
    double R[3][3], d[3] = {m[0] - f->c[0], m[1] - f->c[1], m[2] - f->c[2]}, e[3];
    quat_to_dcm(f->q, R);
    for (int i = 0; i < 3; i++) e[i] = R[i][0] * d[0] + R[i][1] * d[1] + R[i][2] * d[2];
    double norm = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), horiz = sqrt(e[0] * e[0] + e[1] * e[1]);
    double ref = sqrt(f->h * f->h + f->v * f->v);
    if (!(norm > 0.0) || !(ref > 0.0) || !(f->h > 1e-6 * ref)) return 0;
    /* the checks, each widened by the uncertainty: 3 sigma of the bias (in field units) and of the heading */
    double sc = sqrt(fmax(P[6][6], fmax(P[7][7], P[8][8])));   /* the bias: shifts norm, dip and heading */
    double sf = sc + sqrt(fmax(P[9][9], P[10][10]));          /* the field states: norm and dip only */
    /* angles compared through their sine and cosine (no inverse trigonometry in the loop): the dip of m - c
     * against the field's, and its heading (direction in the estimated earth frame) against north */
    double sin_dip = (e[2] * f->h - horiz * f->v) / (norm * ref), cos_dip = (horiz * f->h + e[2] * f->v) / (norm * ref);
    double heading_sd = sqrt(P[2][2]) + sc / f->h;
    /* agreement with the gyro-propagated field: the accepted bias-corrected field m - c, rotated with the
     * gyro and followed over mag_track s; a field that changes while the gyro says the device did not turn
     * is disturbed. The bias error enters both ends (6 sigma); a tracked field with less than mag_track s
     * of accepted samples behind it (one odd first sample) is not a reference yet. */
    if (f->have_tracked == 0.0) {
        memcpy(f->tracked, d, sizeof f->tracked);
        f->have_tracked = 1.0;
        f->tracked_age = 0.0;
    }
    double *g = f->tracked, dg[3] = {d[0] - g[0], d[1] - g[1], d[2] - g[2]};
    double gn = sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    int ok = (f->tracked_age < p->mag_track
              || sqrt(dg[0] * dg[0] + dg[1] * dg[1] + dg[2] * dg[2]) <= p->mag_norm_tol * gn + 6.0 * sc)
             && fabs(norm - ref) <= p->mag_norm_tol * ref + 3.0 * sf
             && within(sin_dip, cos_dip, p->mag_dip_tol + 3.0 * sf / ref)
             && within(e[1] / horiz, e[0] / horiz, p->mag_heading_tol + 3.0 * heading_sd);
    int flags = 0;
    /* hysteresis: within a disturbance (more than a quarter of the recent samples skipped) a sample that
     * happens to agree is skipped too: it would drag the heading and the gyro bias along with the disturbed
     * field. The skipped fraction is low-passed over mag_recovery; above one half (after 0.69 mag_recovery s
     * of skipping) the field the magnetometer sees has changed for good: the bias is re-opened. */
    int use = ok && f->disturbed <= 0.25;
    double alpha = p->mag_recovery > 0.0 ? fmin(1.0, dt / p->mag_recovery) : 1.0;
    f->disturbed += alpha * ((use ? 0.0 : 1.0) - f->disturbed);
    if (!use && f->disturbed >= 0.5) {
        /* keep the heading; the strength and dip start again from this sample, the offset is learnt from
         * rotation (whether the offset or the field changed cannot be told before the device turns) */
        reset_cbias_cov(f, p, p->reopen_cbias_var);
        learn_field(f, m);
        f->disturbed = 0.0;
        memcpy(f->tracked, d, sizeof f->tracked);
        f->tracked_age = 0.0;
        return F_MAG_REJECT | F_RECOVERY;
    }
    if (!use) return F_MAG_REJECT;
    double beta = p->mag_track > 0.0 ? fmin(1.0, dt / p->mag_track) : 1.0;
    for (int i = 0; i < 3; i++) g[i] += beta * dg[i];
    f->tracked_age += dt;
    /* z = m - (R' m_e + c); H rows: R' [m_e]x for dtheta, I for dc, R' e1, R' e3 for (dh, dv) */
    double me[3] = {f->h, 0.0, f->v}, pred[3], r = p->mag_psd * f->h * f->h / (dt > 0.0 ? dt : 1e-3);
    for (int i = 0; i < 3; i++) pred[i] = R[0][i] * me[0] + R[2][i] * me[2] + f->c[i];
    unsigned mask = 3u;   /* no tilt correction from the field */
    for (int i = 0; i < 3; i++) {
        /* row i of R' [m_e]x: (R' [m_e]x)_ij = sum_k R[k][i] (m_e x)_kj, [m_e]x = [[0,-v,0],[v,0,-h],[0,h,0]] */
        int idx[6] = {0, 1, 2, 6 + i, 9, 10};
        double hv[6] = {R[1][i] * me[2], -R[0][i] * me[2] + R[2][i] * me[0], -R[1][i] * me[0], 1.0, R[0][i], R[2][i]};
        scalar_update(P, dx, idx, hv, 6, m[i] - pred[i], r, mask);
    }
    return flags | F_MAG;
}

/* A still device does not turn: the low-passed force (gravity) keeps its direction in the body frame. Below
 * the rest thresholds a slow rotation (a few deg/s) and a gyro bias look alike in the gyro; gravity tells
 * them apart for every axis but the vertical one. Steady: the force turned by no more than rest_turn (rad/s)
 * times the window (sway that averages out), or 3 sigma of its low-pass noise, or half of what the
 * bias-corrected gyro integrates over the window (the gyro's turn that gravity does not show is its bias). */
static int gravity_steady(const Filter *f, const Params *p, double dt)
{
    const double *a0 = f->acc0, *a = f->accb_lp, *r = f->turn;
    double n0 = sqrt(a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2]), n = sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    if (!(n0 > 0.0) || !(n > 0.0)) return 1;
    double seen[3] = {a[1] * a0[2] - a[2] * a0[1], a[2] * a0[0] - a[0] * a0[2], a[0] * a0[1] - a[1] * a0[0]};
    double told[3] = {r[1] * a0[2] - r[2] * a0[1], r[2] * a0[0] - r[0] * a0[2], r[0] * a0[1] - r[1] * a0[0]};
    double angle = sqrt(seen[0] * seen[0] + seen[1] * seen[1] + seen[2] * seen[2]) / (n * n0);
    double gyro = sqrt(told[0] * told[0] + told[1] * told[1] + told[2] * told[2]) / n0;
    double noise = 3.0 * sqrt(f->acc_dev * dt / (2.0 * p->rest_tau)) / n0;
    double slow = p->rest_turn * fabs(f->t - f->t_still);
    return angle <= fmax(fmax(0.5 * gyro, noise), slow);
}

/* rest: low passes of the body-frame gyro and accelerometer over rest_tau; returns 1 when at rest */
static int detect_rest(Filter *f, const Params *p, const double g[3], const double a[3], double dt)
{
    if (f->have_rest == 0.0) {
        memcpy(f->gyr_lp, g, sizeof f->gyr_lp);
        memcpy(f->accb_lp, a, sizeof f->accb_lp);
        f->gyr_dev = f->acc_dev = 0.0;
        memcpy(f->acc0, a, sizeof f->acc0);
        memset(f->turn, 0, sizeof f->turn);
        f->have_rest = 1.0;
        f->t_still = f->t;
        return 0;
    }
    double alpha = fmin(1.0, dt / p->rest_tau), dg = 0.0, da = 0.0, w = 0.0;
    for (int i = 0; i < 3; i++) {
        f->gyr_lp[i] += alpha * (g[i] - f->gyr_lp[i]);
        f->accb_lp[i] += alpha * (a[i] - f->accb_lp[i]);
        dg += (g[i] - f->gyr_lp[i]) * (g[i] - f->gyr_lp[i]);
        da += (a[i] - f->accb_lp[i]) * (a[i] - f->accb_lp[i]);
        w += (f->gyr_lp[i] - f->b[i]) * (f->gyr_lp[i] - f->b[i]);
        f->turn[i] += (g[i] - f->b[i]) * dt;
    }
    f->gyr_dev += alpha * (dg / 3.0 - f->gyr_dev);
    f->acc_dev += alpha * (da / 3.0 - f->acc_dev);
    if (w > p->rest_gyr * p->rest_gyr || da > p->rest_acc * p->rest_acc) {
        f->t_still = f->t;
        f->still = 0.0;
        memcpy(f->acc0, f->accb_lp, sizeof f->acc0);
        memset(f->turn, 0, sizeof f->turn);
        return 0;
    }
    f->still = fabs(f->t - f->t_still) >= p->rest_time && gravity_steady(f, p, dt);
    return f->still != 0.0;
}

static int update_rest(Filter *f, const Params *p, const double g[3], double dt, double dx[NX])
{
    double r = fmax(p->gyr_psd / dt, f->gyr_dev), one = 1.0;
    for (int i = 0; i < 3; i++) {
        int row = 3 + i;
        scalar_update(f->P, dx, &row, &one, 1, g[i] - f->b[i], r, 0);
    }
    return F_REST;
}

static void start_filter(Filter *f, const Params *p, const double q0[4])
{
    memset(f, 0, sizeof *f);
    memcpy(f->q, q0, sizeof f->q);
    quat_normalize(f->q);
    reset_orientation_cov(f, p);
    for (int i = 3; i < 6; i++) f->P[i][i] = p->init_bias_var;
    reset_cbias_cov(f, p, p->init_cbias_var);
}

/* the correlations of a first field sample: the heading, the field states and the bias error all come from
 * the one unknown bias error dc (m = R' m_e + c): dpsi = R[1,:] dc / h, dh = -R[0,:] dc, dv = -R[2,:] dc */
static void correlate_start(Filter *f, const Params *p)
{
    double R[3][3], J[3][3];
    quat_to_dcm(f->q, R);
    for (int j = 0; j < 3; j++) {
        J[0][j] = R[1][j] / f->h;
        J[1][j] = -R[0][j];
        J[2][j] = -R[2][j];
    }
    int idx[3] = {2, 9, 10};
    double var = p->init_cbias_var;
    for (int a = 0; a < 3; a++) {
        for (int b = 0; b < 3; b++) {
            double s = 0.0;
            for (int k = 0; k < 3; k++) s += J[a][k] * J[b][k];
            f->P[idx[a]][idx[b]] = var * s + (a == b ? f->P[idx[a]][idx[a]] : 0.0);   /* + own variance */
        }
        for (int k = 0; k < 3; k++) f->P[idx[a]][6 + k] = f->P[6 + k][idx[a]] = var * J[a][k];
    }
}

static int step(Filter *f, const Params *p, const double *g, const double *a, const double *m, int mag_new, double dt)
{
    int fl = 0, gyr_ok = finite3(g);
    double dx[NX] = {0};
    if (dt > p->max_gap) {
        reset_orientation_cov(f, p);
        f->t += p->direction * dt;
        f->t_acc_ok = f->t - p->direction * p->acc_recovery;
        f->have_rest = 0.0;
        fl |= F_GAP;
    } else if (dt > 0.0) {
        if (gyr_ok) propagate(f, p, g, dt);
        f->t += p->direction * dt;
    }
    int acc_ok = finite3(a), changed = 0;
    if (acc_ok) {
        fl |= update_acc(f, p, a, dt, dx);
        changed = fl & F_ACC;
    }
    if (gyr_ok && acc_ok && dt > 0.0 && dt <= p->max_gap && detect_rest(f, p, g, a, dt)) {
        fl |= update_rest(f, p, g, dt, dx);
        changed = 1;
    }
    if (changed) inject(f, dx);
    if (mag_new && finite3(m) && (m[0] != 0.0 || m[1] != 0.0 || m[2] != 0.0)) {
        double dm[NX] = {0};
        int first = f->have_field == 0.0;
        if (first) {
            learn_field(f, m);
            correlate_start(f, p);
        }
        int mf = update_mag(f, p, m, dt, dm);
        if (mf & F_MAG) inject(f, dm);
        fl |= mf;
    }
    if (fl & (F_ACC | F_MAG | F_REST)) mirror(f->P);
    return fl;
}

/* ---- Python interface ---- */

#define BUFFER_OWNER "_mekf"
#include "buffers.h"

typedef struct {
    double started;
    Filter f;
} Saved;

#define STATE_SIZE ((Py_ssize_t)((sizeof(Saved) + sizeof(double) - 1) / sizeof(double)))
#define NBUF 12

PyDoc_STRVAR(run_doc,
"run(gyr, acc, mag, mag_new, dt, q0, quat_out, bias_out, cbias_out, cov_out, flags_out, state, **params)\n\n"
"gyr, acc, mag: (N, 3) float64 (rad/s, m/s^2, field unit; mag held per IMU sample), mag_new: (N,) uint8 or\n"
"None (every row new), dt: (N,) s, dt[k] the step from sample k-1 to k. q0 (4,) body->NED. Writes quat_out\n"
"(N, 4) body->NED and, when not None, bias_out (N, 3) rad/s, cbias_out (N, 3) field unit, cov_out (N, 6)\n"
"orientation covariance [xx, xy, xz, yy, yz, zz] rad^2 (earth frame), flags_out (N,) uint8.\n"
"state: a float64 buffer of STATE_SIZE items, zeros at first; the filter continues from it (block by block).\n"
"direction=-1 runs the arrays from the last row to the first (time reversed; the state must hold a started\n"
"filter or q0 the orientation at the last row). Parameters: keywords, SI units.");

static PyObject *run(PyObject *self, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"gyr", "acc", "mag", "mag_new", "dt", "q0", "quat_out", "bias_out", "cbias_out",
                               "cov_out", "flags_out", "state", "orient_psd", "gyr_psd", "bias_psd", "cbias_psd",
                               "field_psd",
                               "acc_psd", "mag_psd", "gravity", "acc_tau", "acc_norm_tol", "acc_recovery",
                               "mag_norm_tol", "mag_dip_tol", "mag_heading_tol", "mag_recovery", "rest_tau",
                               "rest_gyr", "rest_acc", "rest_time", "rest_turn", "max_gap", "init_tilt_var",
                               "init_heading_var", "init_bias_var", "init_cbias_var", "reopen_cbias_var",
                               "init_field_var", "mag_track",
                               "direction", NULL};
    PyObject *objs[NBUF];
    Params p;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOOOOOOOOOOO$ddddddddddddddddddddddddddddd", keywords,
            &objs[0], &objs[1], &objs[2], &objs[3], &objs[4], &objs[5], &objs[6], &objs[7], &objs[8], &objs[9],
            &objs[10], &objs[11], &p.orient_psd, &p.gyr_psd, &p.bias_psd, &p.cbias_psd, &p.field_psd, &p.acc_psd,
            &p.mag_psd,
            &p.gravity, &p.acc_tau, &p.acc_norm_tol, &p.acc_recovery, &p.mag_norm_tol, &p.mag_dip_tol,
            &p.mag_heading_tol, &p.mag_recovery, &p.rest_tau, &p.rest_gyr, &p.rest_acc, &p.rest_time, &p.rest_turn,
            &p.max_gap, &p.init_tilt_var, &p.init_heading_var, &p.init_bias_var, &p.init_cbias_var,
            &p.reopen_cbias_var, &p.init_field_var, &p.mag_track,
            &p.direction))
        return NULL;
    p.direction = p.direction < 0 ? -1.0 : 1.0;
    Py_buffer b_gyr;
    if (PyObject_GetBuffer(objs[0], &b_gyr, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = b_gyr.len / (3 * (Py_ssize_t)sizeof(double));
    PyBuffer_Release(&b_gyr);
    Py_buffer views[NBUF];
    const char *names[NBUF] = {"gyr", "acc", "mag", "mag_new", "dt", "q0", "quat_out", "bias_out", "cbias_out",
                               "cov_out", "flags_out", "state"};
    const char kinds[NBUF] = {'d', 'd', 'd', 'B', 'd', 'd', 'd', 'd', 'd', 'd', 'B', 'd'};
    const Py_ssize_t counts[NBUF] = {3 * n, 3 * n, 3 * n, n, n, 4, 4 * n, 3 * n, 3 * n, 6 * n, n, STATE_SIZE};
    const int optional[NBUF] = {0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 1, 0};
    int used = get_buffers(NBUF, objs, views, names, kinds, counts, optional, 6), error = used < NBUF;
    if (!error) {
        const double *gyr = views[0].buf, *acc = views[1].buf, *mag = views[2].buf, *dt = views[4].buf;
        const unsigned char *mag_new = views[3].buf;
        double *quat = views[6].buf, *bias = views[7].buf, *cbias = views[8].buf, *cov = views[9].buf;
        unsigned char *flags = views[10].buf;
        Saved *saved = views[11].buf;
        Filter *f = &saved->f;
        if (saved->started == 0.0) {
            start_filter(f, &p, views[5].buf);
            saved->started = 1.0;
        }
        int back = p.direction < 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            Py_ssize_t k = back ? n - 1 - i : i;
            int fl;
            if (back) {   /* the step back from row k+1 (its gyro, its dt), then the measurements at k */
                Py_ssize_t kk = k + 1;
                double step_dt = kk < n ? dt[kk] : 0.0;
                const double *gs = kk < n ? gyr + 3 * kk : gyr + 3 * k;
                fl = step(f, &p, gs, acc + 3 * k, mag + 3 * k, mag_new ? mag_new[k] : 1, step_dt);
            } else {
                fl = step(f, &p, gyr + 3 * k, acc + 3 * k, mag + 3 * k, mag_new ? mag_new[k] : 1, dt[k]);
            }
            memcpy(quat + 4 * k, f->q, sizeof f->q);
            if (bias) memcpy(bias + 3 * k, f->b, sizeof f->b);
            if (cbias) memcpy(cbias + 3 * k, f->c, sizeof f->c);
            if (cov) {
                double *c = cov + 6 * k;
                c[0] = f->P[0][0]; c[1] = f->P[0][1]; c[2] = f->P[0][2];
                c[3] = f->P[1][1]; c[4] = f->P[1][2]; c[5] = f->P[2][2];
            }
            if (flags) flags[k] = (unsigned char)fl;
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < used; i++)
        if (views[i].obj) PyBuffer_Release(&views[i]);
    if (error) return NULL;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(combine_doc,
"combine(quat_f, cov_f, quat_b, cov_b, out) -> None\n\n"
"Two-filter smoother (Fraser & Potter 1969) on the orientation: the forward and backward estimates (N, 4)\n"
"with their (N, 6) earth-frame error covariances, weighted by them: out = Exp(P_f (P_f + P_b)^-1 d) (x) q_f,\n"
"d = Log(q_b (x) q_f*). out (N, 4) may be quat_b.");

static PyObject *combine(PyObject *self, PyObject *args)
{
    PyObject *objs[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &objs[0], &objs[1], &objs[2], &objs[3], &objs[4])) return NULL;
    Py_buffer b0;
    if (PyObject_GetBuffer(objs[0], &b0, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = b0.len / (4 * (Py_ssize_t)sizeof(double));
    PyBuffer_Release(&b0);
    Py_buffer views[5];
    const char *names[5] = {"quat_f", "cov_f", "quat_b", "cov_b", "out"};
    const Py_ssize_t counts[5] = {4 * n, 6 * n, 4 * n, 6 * n, 4 * n};
    int used = 0, error = 0;
    for (; used < 5; used++)
        if (get_buffer(objs[used], &views[used], names[used], 'd', counts[used], used == 4) < 0) {
            error = 1;
            break;
        }
    if (!error) {
        const double *qf = views[0].buf, *cf = views[1].buf, *qb = views[2].buf, *cb = views[3].buf;
        double *out = views[4].buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < n; k++) {
            const double *a = qf + 4 * k, *b = qb + 4 * k, *pf = cf + 6 * k, *pb = cb + 6 * k;
            double conj[4] = {a[0], -a[1], -a[2], -a[3]}, e[4], q[4];
            quat_mul(b, conj, e);
            double sgn = e[0] < 0 ? -2.0 : 2.0, d[3] = {sgn * e[1], sgn * e[2], sgn * e[3]};
            double F[3][3] = {{pf[0], pf[1], pf[2]}, {pf[1], pf[3], pf[4]}, {pf[2], pf[4], pf[5]}};
            double S[3][3] = {{pf[0] + pb[0], pf[1] + pb[1], pf[2] + pb[2]},
                              {pf[1] + pb[1], pf[3] + pb[3], pf[4] + pb[4]},
                              {pf[2] + pb[2], pf[4] + pb[4], pf[5] + pb[5]}};
            double I[3][3];   /* inverse of the symmetric S by cofactors */
            I[0][0] = S[1][1] * S[2][2] - S[1][2] * S[2][1];
            I[0][1] = S[0][2] * S[2][1] - S[0][1] * S[2][2];
            I[0][2] = S[0][1] * S[1][2] - S[0][2] * S[1][1];
            I[1][1] = S[0][0] * S[2][2] - S[0][2] * S[2][0];
            I[1][2] = S[0][2] * S[1][0] - S[0][0] * S[1][2];
            I[2][2] = S[0][0] * S[1][1] - S[0][1] * S[1][0];
            I[1][0] = I[0][1]; I[2][0] = I[0][2]; I[2][1] = I[1][2];
            double det = S[0][0] * I[0][0] + S[0][1] * I[1][0] + S[0][2] * I[2][0];
            if (!(det > 0.0) || !isfinite(det) || !isfinite(d[0] + d[1] + d[2]) || !isfinite(a[0])) {
                memcpy(out + 4 * k, isfinite(a[0]) ? a : b, 4 * sizeof(double));
                continue;
            }
            double y[3], w[3];
            for (int i = 0; i < 3; i++) y[i] = (I[i][0] * d[0] + I[i][1] * d[1] + I[i][2] * d[2]) / det;
            for (int i = 0; i < 3; i++) w[i] = F[i][0] * y[0] + F[i][1] * y[1] + F[i][2] * y[2];
            quat_exp(w, e);
            quat_mul(e, a, q);
            quat_normalize(q);
            memcpy(out + 4 * k, q, sizeof q);
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < used; i++) PyBuffer_Release(&views[i]);
    if (error) return NULL;
    Py_RETURN_NONE;
}

PyDoc_STRVAR(reverse_doc,
"reverse(state, *, init_tilt_var, init_heading_var, init_cbias_var, init_field_var) -> None\n\n"
"Turn a forward filter's final state into the start of a backward pass over the same recording. The gyro\n"
"bias (a property of the gyroscope) is kept with its covariance. What the magnetometer sees can change at\n"
"an instant (a magnet attached): the magnetometer bias and the field keep the forward's final values as\n"
"the starting point but restart from the priors of the forward's start (init_cbias_var: a calibrated\n"
"sensor; init_field_var), and the orientation covariance is re-opened (init_tilt_var, init_heading_var),\n"
"so that the backward heading and its covariance come from the backward measurements alone.");

static PyObject *reverse(PyObject *self, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"state", "init_tilt_var", "init_heading_var", "init_cbias_var", "init_field_var",
                               NULL};
    PyObject *obj;
    Params p;
    memset(&p, 0, sizeof p);
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "O$dddd", keywords, &obj, &p.init_tilt_var,
                                     &p.init_heading_var, &p.init_cbias_var, &p.init_field_var))
        return NULL;
    Py_buffer view;
    if (get_buffer(obj, &view, "state", 'd', STATE_SIZE, 1) < 0) return NULL;
    Filter *f = &((Saved *)view.buf)->f;
    reset_cbias_cov(f, &p, p.init_cbias_var);
    reset_orientation_cov(f, &p);
    f->have_rest = 0.0;
    f->have_lp = 0.0;
    f->have_tracked = 0.0;
    f->disturbed = 0.0;
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"run", (PyCFunction)(void (*)(void))run, METH_VARARGS | METH_KEYWORDS, run_doc},
    {"combine", combine, METH_VARARGS, combine_doc},
    {"reverse", (PyCFunction)(void (*)(void))reverse, METH_VARARGS | METH_KEYWORDS, reverse_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_mekf",
    "Orientation EKF with gyro and magnetometer bias states; see imutool.fusion.mekf.", -1, methods};

PyMODINIT_FUNC PyInit__mekf(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddIntConstant(m, "STATE_SIZE", (long)STATE_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
