/* dhlearn._fastkin: small-batch DH kinematics and Levenberg-Marquardt IK in C.
 *
 * The batched torch kernels (dhlearn/kinematics/dh.py, dhlearn/ik/lm.py) are fast per pose on
 * big batches, but one call at batch 1 costs tens of microseconds of torch dispatch. This core
 * does the same arithmetic for one configuration at a time, in double precision, with no heap
 * allocation on the hot path (fixed arrays of MAXJ joints), so a single FK / Jacobian / IK call
 * costs what the arithmetic costs. dhlearn/kinematics/fast.py is the only caller; it checks
 * shapes, dtypes and contiguity before handing raw buffers here.
 *
 * Conventions (the same as dh.py):
 *   modified (Craig): T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)
 *   standard:         T_i = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i)
 *   theta_i = q_i + theta_offset_i; a tool transform follows the last frame.
 * Geometric Jacobian: column i = [z_i x (p_tool - o_i); z_i], base frame, rows [v; omega].
 * IK: lm.py's damped least squares on the log-map error, one seed at a time (see ik_one).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAXJ 16
#define TWO_PI 6.283185307179586476925286766559
#define HALF_PI 1.5707963267948966192313216916398
#define NSRC 7

typedef struct {
    int n, modified, has_tool;
    double ca[MAXJ], sa[MAXJ], a[MAXJ], d[MAXJ], off[MAXJ];
    double lo[MAXJ], hi[MAXJ];
    double tool[16]; /* row-major 4x4 */
    /* Where the parameters were read from (the robot's buffers, in the order alpha, a, d,
     * theta_offset, lower, upper, T_last_tool), their types and the values read: each call
     * compares the buffers' current addresses and contents with these (a few dozen loads), so
     * an edit of any kind (in place, through .data, through a numpy view) is never missed. */
    const void *src[NSRC];
    int src_f32[NSRC];
    double raw[6 * MAXJ + 16];
} Arm;

static const char *ARM_CAPSULE = "dhlearn._fastkin.Arm";

/* ------------------------------------------------------------------ kinematics */

/* Tool pose (row-major 4x4, last row written too) and, if J != NULL, the 6 x n Jacobian
 * (row-major). The order of operations follows dh.py's column walk. */
static void kin(const Arm *arm, const double *q, double *T, double *J)
{
    const int n = arm->n;
    double x[3] = {1, 0, 0}, y[3] = {0, 1, 0}, z[3] = {0, 0, 1}, p[3] = {0, 0, 0};
    double ax[MAXJ][3], org[MAXJ][3];
    for (int i = 0; i < n; i++) {
        const double th = q[i] + arm->off[i];
        const double c = cos(th), s = sin(th), ca = arm->ca[i], sa = arm->sa[i];
        double t0, t1;
        if (arm->modified) {
            for (int k = 0; k < 3; k++) p[k] += arm->a[i] * x[k];
            for (int k = 0; k < 3; k++) { t0 = ca * y[k] + sa * z[k]; t1 = ca * z[k] - sa * y[k]; y[k] = t0; z[k] = t1; }
            for (int k = 0; k < 3; k++) { t0 = c * x[k] + s * y[k]; t1 = c * y[k] - s * x[k]; x[k] = t0; y[k] = t1; }
            for (int k = 0; k < 3; k++) p[k] += arm->d[i] * z[k];
            for (int k = 0; k < 3; k++) { ax[i][k] = z[k]; org[i][k] = p[k]; }
        } else {
            for (int k = 0; k < 3; k++) { ax[i][k] = z[k]; org[i][k] = p[k]; }
            for (int k = 0; k < 3; k++) { t0 = c * x[k] + s * y[k]; t1 = c * y[k] - s * x[k]; x[k] = t0; y[k] = t1; }
            for (int k = 0; k < 3; k++) p[k] += arm->d[i] * z[k] + arm->a[i] * x[k];
            for (int k = 0; k < 3; k++) { t0 = ca * y[k] + sa * z[k]; t1 = ca * z[k] - sa * y[k]; y[k] = t0; z[k] = t1; }
        }
    }
    if (arm->has_tool) {
        const double *R = arm->tool;
        double nx[3], ny[3], nz[3];
        for (int k = 0; k < 3; k++) {
            p[k] += R[3] * x[k] + R[7] * y[k] + R[11] * z[k];
            nx[k] = R[0] * x[k] + R[4] * y[k] + R[8] * z[k];
            ny[k] = R[1] * x[k] + R[5] * y[k] + R[9] * z[k];
            nz[k] = R[2] * x[k] + R[6] * y[k] + R[10] * z[k];
        }
        memcpy(x, nx, sizeof x); memcpy(y, ny, sizeof y); memcpy(z, nz, sizeof z);
    }
    if (T) {
        for (int k = 0; k < 3; k++) { T[4 * k] = x[k]; T[4 * k + 1] = y[k]; T[4 * k + 2] = z[k]; T[4 * k + 3] = p[k]; }
        T[12] = T[13] = T[14] = 0.0; T[15] = 1.0;
    }
    if (J) {
        for (int i = 0; i < n; i++) {
            const double *w = ax[i];
            const double r0 = p[0] - org[i][0], r1 = p[1] - org[i][1], r2 = p[2] - org[i][2];
            J[0 * n + i] = w[1] * r2 - w[2] * r1;
            J[1 * n + i] = w[2] * r0 - w[0] * r2;
            J[2 * n + i] = w[0] * r1 - w[1] * r0;
            J[3 * n + i] = w[0];
            J[4 * n + i] = w[1];
            J[5 * n + i] = w[2];
        }
    }
}

/* ------------------------------------------------------------------ rotations and solves */

/* SO(3) log of M (row-major 3x3 inside a 4x4 or 3x3 with stride): as rotations.rotation_log. */
static void rot_log(const double M[3][3], double w[3])
{
    double v[3] = {0.5 * (M[2][1] - M[1][2]), 0.5 * (M[0][2] - M[2][0]), 0.5 * (M[1][0] - M[0][1])};
    const double c = 0.5 * (M[0][0] + M[1][1] + M[2][2] - 1.0);
    const double s = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    const double theta = atan2(s, c);
    if (c < -0.99) {
        /* near pi the skew part vanishes: (M + M^T)/2 - c I = (1 - c) a a^T */
        double B[3][3];
        for (int r = 0; r < 3; r++)
            for (int k = 0; k < 3; k++) B[r][k] = 0.5 * (M[r][k] + M[k][r]) - (r == k ? c : 0.0);
        int kk = 0;
        for (int k = 1; k < 3; k++)
            if (B[k][k] > B[kk][kk]) kk = k;
        double col[3] = {B[0][kk], B[1][kk], B[2][kk]};
        double nrm = sqrt(col[0] * col[0] + col[1] * col[1] + col[2] * col[2]);
        if (nrm < 1e-300) nrm = 1e-300;
        const double dot = col[0] * v[0] + col[1] * v[1] + col[2] * v[2];
        const double sg = dot < 0 ? -1.0 : 1.0;
        for (int k = 0; k < 3; k++) w[k] = col[k] / nrm * sg * theta;
        return;
    }
    const double scale = s > 1e-7 ? theta / s : 1.0 + theta * theta / 6.0;
    for (int k = 0; k < 3; k++) w[k] = v[k] * scale;
}

/* Errors of pose T (4x4) against goal (4x4 pose, or 3-vector position): dp, dw, norms. */
static void errors(const double *T, const double *goal, int is_pose, double dp[3], double dw[3],
                   double *pe, double *re)
{
    if (!is_pose) {
        for (int k = 0; k < 3; k++) dp[k] = goal[k] - T[4 * k + 3];
        dw[0] = dw[1] = dw[2] = 0.0;
        *pe = sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]);
        *re = 0.0;
        return;
    }
    for (int k = 0; k < 3; k++) dp[k] = goal[4 * k + 3] - T[4 * k + 3];
    double M[3][3]; /* R_goal R^T */
    for (int r = 0; r < 3; r++)
        for (int k = 0; k < 3; k++)
            M[r][k] = goal[4 * r] * T[4 * k] + goal[4 * r + 1] * T[4 * k + 1] + goal[4 * r + 2] * T[4 * k + 2];
    rot_log(M, dw);
    *pe = sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]);
    *re = sqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]);
}

/* Solve A y = b (m x m, m <= 6) in place by Gaussian elimination with partial pivoting. */
static void solve_small(int m, double A[6][6], double b[6])
{
    for (int c = 0; c < m; c++) {
        int piv = c;
        for (int r = c + 1; r < m; r++)
            if (fabs(A[r][c]) > fabs(A[piv][c])) piv = r;
        if (piv != c) {
            for (int k = 0; k < m; k++) { double t = A[c][k]; A[c][k] = A[piv][k]; A[piv][k] = t; }
            double t = b[c]; b[c] = b[piv]; b[piv] = t;
        }
        const double dinv = A[c][c] != 0.0 ? 1.0 / A[c][c] : 0.0;
        for (int r = c + 1; r < m; r++) {
            const double f = A[r][c] * dinv;
            if (f == 0.0) continue;
            for (int k = c; k < m; k++) A[r][k] -= f * A[c][k];
            b[r] -= f * b[c];
        }
    }
    for (int c = m - 1; c >= 0; c--) {
        double s = b[c];
        for (int k = c + 1; k < m; k++) s -= A[c][k] * b[k];
        b[c] = A[c][c] != 0.0 ? s / A[c][c] : 0.0;
    }
}

/* Damped least-squares step dq = Jw^T (Jw Jw^T + lam I)^-1 e_w (lm.py's _step).
 * lam < 0: lam = lam_scale |e_w|^2 + lam_min. */
static void dls_step(int n, const double *J, const double dp[3], const double dw[3], int is_pose, double rw,
                     double lam_scale, double lam_min, double lam, double *dq)
{
    const int m = is_pose ? 6 : 3;
    double Jw[6][MAXJ], e[6];
    for (int r = 0; r < m; r++) {
        const double f = r < 3 ? 1.0 : rw;
        for (int i = 0; i < n; i++) Jw[r][i] = f * J[r * n + i];
        e[r] = r < 3 ? dp[r] : rw * dw[r - 3];
    }
    if (lam < 0) {
        double ee = 0.0;
        for (int r = 0; r < m; r++) ee += e[r] * e[r];
        lam = lam_min + ee * lam_scale;
    }
    double A[6][6];
    for (int r = 0; r < m; r++)
        for (int k = r; k < m; k++) {
            double s = 0.0;
            for (int i = 0; i < n; i++) s += Jw[r][i] * Jw[k][i];
            A[r][k] = A[k][r] = s;
        }
    for (int r = 0; r < m; r++) A[r][r] += lam;
    solve_small(m, A, e);
    for (int i = 0; i < n; i++) {
        double s = 0.0;
        for (int r = 0; r < m; r++) s += Jw[r][i] * e[r];
        dq[i] = s;
    }
}

/* ------------------------------------------------------------------ random numbers */

/* xoshiro256** seeded by splitmix64: the initial configurations come from this explicit
 * state (seeded by the caller), never from a hidden global one. */
typedef struct { uint64_t s[4]; } Rng;

static uint64_t splitmix64(uint64_t *x)
{
    uint64_t z = (*x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static void rng_seed(Rng *r, uint64_t seed)
{
    for (int k = 0; k < 4; k++) r->s[k] = splitmix64(&seed);
}

static inline uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static double rng_uniform(Rng *r)
{
    uint64_t *s = r->s;
    const uint64_t out = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3];
    s[2] ^= t; s[3] = rotl(s[3], 45);
    return (double)(out >> 11) * 0x1.0p-53;
}

/* ------------------------------------------------------------------ IK */

typedef struct {
    double pos_tol, rot_tol, rot_weight, lam_scale, lam_min;
    int max_seeds, max_iter, early_reseed, refine_iters, polish, round_f32;
} IKOpts;

#define DUD_MARGIN 0.1 /* rad outside the limits that marks a seed close to a solution as a dud (lm.py) */
#define AT_LIMIT_ITERS 10 /* projected steps tried from a seed that converged just outside a limit */
#define NEAR_E 1e-4    /* m^2: squared weighted error below which a seed has chosen its branch (lm.py) */

static inline double wrap_into(double q, double lo) { double r = fmod(q - lo, TWO_PI); if (r < 0) r += TWO_PI; return lo + r; }

typedef struct { double pe, re, E; } Err;

static Err measure(const Arm *arm, const double *q, const double *goal, int is_pose, double rw,
                   double *J, double dp[3], double dw[3])
{
    double T[16];
    Err e;
    kin(arm, q, T, J);
    errors(T, goal, is_pose, dp, dw, &e.pe, &e.re);
    e.E = e.pe * e.pe + (rw * e.re) * (rw * e.re);
    return e;
}

/* Monotone projected LM from in-limit q (lm.py's _refine): steps clamped into the limits and
 * kept only if they lower the error (else the damping grows). q is updated in place; returns
 * converged, the final errors in *out. */
static int refine(const Arm *arm, double *q, const double *goal, int is_pose, double rw, const IKOpts *o,
                  int iters, Err *out, int64_t *used)
{
    const int n = arm->n;
    double J[6 * MAXJ], Jn[6 * MAXJ], dp[3], dw[3], dpn[3], dwn[3], qn[MAXJ], dq[MAXJ];
    Err e = measure(arm, q, goal, is_pose, rw, J, dp, dw);
    double lam = 1e-2;
    for (int k = 0; k < iters; k++) {
        if (e.pe <= o->pos_tol && (!is_pose || e.re <= o->rot_tol)) break;
        dls_step(n, J, dp, dw, is_pose, rw, 0.0, 0.0, lam, dq);
        for (int i = 0; i < n; i++) qn[i] = fmin(fmax(q[i] + dq[i], arm->lo[i]), arm->hi[i]);
        Err en = measure(arm, qn, goal, is_pose, rw, Jn, dpn, dwn);
        (*used)++;
        if (en.E < e.E) {
            e = en;
            memcpy(q, qn, sizeof(double) * n); memcpy(J, Jn, sizeof(double) * 6 * n);
            memcpy(dp, dpn, sizeof dp[0] * 3); memcpy(dw, dwn, sizeof dw[0] * 3);
            lam = fmax(lam / 3.0, o->lam_min);
        } else {
            lam = fmin(lam * 4.0, 1e6);
        }
    }
    *out = e;
    return e.pe <= o->pos_tol && (!is_pose || e.re <= o->rot_tol);
}

/* One goal, lm.py's semantics with its seeds run one after another instead of side by side:
 * seeds are the warm start q0 (if any), then uniform configurations within the limits; steps are
 * free; a converged seed is wrapped by 2 pi into [lower, lower + 2 pi) and solves the goal if
 * that is inside the limits; a seed ends when it converges, after max_iter iterations (3 x
 * max_iter for a close, in-limit, slow seed), or early when it is close to a solution that is
 * more than DUD_MARGIN outside the limits. Then a polishing step; if no seed solved the goal,
 * projected LM (refine) from the best in-limit point. Returns converged; q within limits. */
static int ik_one(const Arm *arm, const double *goal, int is_pose, const double *q0, const IKOpts *o, Rng *rng,
                  double *q_out, double *pe_out, double *re_out, int64_t *iters_out, int64_t *seeds_out)
{
    const int n = arm->n;
    const double rw = is_pose ? o->rot_weight : 0.0;
    double q[MAXJ], qw[MAXJ], dq[MAXJ], J[6 * MAXJ], dp[3], dw[3];
    double best_q[MAXJ], any_q[MAXJ], s_q[MAXJ];
    double best_E = INFINITY, any_E = INFINITY;
    int64_t iters = 0, seeds = 0;
    int solved = 0;
    double pe_sol = INFINITY, re_sol = INFINITY;
    for (int i = 0; i < n; i++) best_q[i] = any_q[i] = arm->lo[i];

    for (int sd = 0; sd < o->max_seeds && !solved; sd++) {
        seeds++;
        if (sd == 0 && q0)
            for (int i = 0; i < n; i++) q[i] = q0[i];
        else
            for (int i = 0; i < n; i++) q[i] = arm->lo[i] + rng_uniform(rng) * (arm->hi[i] - arm->lo[i]);
        double s_E = INFINITY;
        memcpy(s_q, q, sizeof(double) * n);
        for (int it = 1;; it++) {
            Err e = measure(arm, q, goal, is_pose, rw, J, dp, dw);
            iters++;
            const int conv = e.pe <= o->pos_tol && (!is_pose || e.re <= o->rot_tol);
            /* over: how far outside the limits (0 inside), going either way round the circle:
             * lm.py measures qw - hi only, so an angle just below a lower limit looks far out */
            double over = 0.0;
            for (int i = 0; i < n; i++) {
                qw[i] = wrap_into(q[i], arm->lo[i]);
                if (qw[i] > arm->hi[i]) {
                    const double out = fmin(qw[i] - arm->hi[i], arm->lo[i] + TWO_PI - qw[i]);
                    if (out > over) over = out;
                }
            }
            const int inl = over <= 0;
            if (inl && e.E < s_E) { s_E = e.E; memcpy(s_q, qw, sizeof(double) * n); }
            if (conv && inl) {
                solved = 1;
                memcpy(q_out, qw, sizeof(double) * n);
                pe_sol = e.pe; re_sol = e.re;
                break;
            }
            const int slow_ok = e.E < NEAR_E && inl && it < 3 * o->max_iter;
            int end = conv || (it >= o->max_iter && !slow_ok);
            if (o->early_reseed) end |= e.E < NEAR_E && over > DUD_MARGIN;
            if (conv && !inl && over <= DUD_MARGIN) {
                /* converged just outside a limit: the solution sits at (or within DUD_MARGIN of) the
                 * limit, which free steps cross. lm.py re-seeds here (and projects only when every
                 * seed failed); a few projected steps from the clamped point usually land on it. */
                double qc[MAXJ];
                Err ec;
                for (int i = 0; i < n; i++)  /* onto the nearer limit, going round the circle */
                    qc[i] = qw[i] <= arm->hi[i] ? qw[i]
                          : qw[i] - arm->hi[i] <= arm->lo[i] + TWO_PI - qw[i] ? arm->hi[i] : arm->lo[i];
                if (refine(arm, qc, goal, is_pose, rw, o, AT_LIMIT_ITERS, &ec, &iters)) {
                    solved = 1;
                    memcpy(q_out, qc, sizeof(double) * n);
                    pe_sol = ec.pe; re_sol = ec.re;
                    break;
                }
            }
            if (end) {
                if (isfinite(s_E) && s_E < best_E) { best_E = s_E; memcpy(best_q, s_q, sizeof(double) * n); }
                if (isfinite(e.E) && e.E < any_E) { any_E = e.E; memcpy(any_q, qw, sizeof(double) * n); }
                break;
            }
            dls_step(n, J, dp, dw, is_pose, rw, o->lam_scale, o->lam_min, -1.0, dq);
            for (int i = 0; i < n; i++) q[i] += dq[i];
        }
    }

    if (solved && o->polish) {
        /* one more Gauss-Newton step: the error drops from the tolerance to rounding */
        double qn[MAXJ], T[16], dpn[3], dwn[3], pen, ren;
        measure(arm, q_out, goal, is_pose, rw, J, dp, dw);
        dls_step(n, J, dp, dw, is_pose, rw, o->lam_scale, o->lam_min, -1.0, dq);
        int inlim = 1;
        for (int i = 0; i < n; i++) {
            qn[i] = wrap_into(q_out[i] + dq[i], arm->lo[i]);
            if (qn[i] > arm->hi[i]) inlim = 0;
        }
        kin(arm, qn, T, NULL);
        errors(T, goal, is_pose, dpn, dwn, &pen, &ren);
        if (inlim && pen <= pe_sol && ren <= re_sol) {
            memcpy(q_out, qn, sizeof(double) * n);
            pe_sol = pen; re_sol = ren;
        }
    }

    if (!solved) {
        /* best in-limit end, else the clamped best end of any seed; then monotone projected LM */
        if (isfinite(best_E)) memcpy(q, best_q, sizeof(double) * n);
        else for (int i = 0; i < n; i++) q[i] = fmin(fmax(any_q[i], arm->lo[i]), arm->hi[i]);
        Err e;
        int64_t refined = 0; /* lm.py does not count the refining iterations either */
        solved = refine(arm, q, goal, is_pose, rw, o, o->refine_iters, &e, &refined);
        memcpy(q_out, q, sizeof(double) * n);
        pe_sol = e.pe; re_sol = e.re;
    }

    if (o->round_f32) {
        /* the caller returns float32: judge the float32 angles (clamped into the float32 limits) */
        double T[16];
        for (int i = 0; i < n; i++) {
            float v = (float)q_out[i], lo = (float)arm->lo[i], hi = (float)arm->hi[i];
            q_out[i] = (double)(v < lo ? lo : v > hi ? hi : v);
        }
        kin(arm, q_out, T, NULL);
        errors(T, goal, is_pose, dp, dw, &pe_sol, &re_sol);
        solved = pe_sol <= o->pos_tol && (!is_pose || re_sol <= o->rot_tol);
    }
    *pe_out = pe_sol; *re_out = is_pose ? re_sol : 0.0;
    *iters_out = iters; *seeds_out = seeds;
    return solved;
}

/* ------------------------------------------------------------------ Python glue */

static void arm_free(PyObject *cap) { PyMem_Free(PyCapsule_GetPointer(cap, ARM_CAPSULE)); }

static const Arm *get_arm(PyObject *obj)
{
    return (const Arm *)PyCapsule_GetPointer(obj, ARM_CAPSULE);
}

/* Writable (or readable) contiguous buffer of at least `count` items of format 'd'/'f'/'?'/'q'. */
static int get_buf(PyObject *obj, Py_buffer *view, int writable, char fmt, Py_ssize_t count, const char *what)
{
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    int ok = f[0] == fmt && f[1] == 0;
    if (fmt == 'q' && (f[0] == 'l' && f[1] == 0) && view->itemsize == 8) ok = 1;
    if (!ok || view->len < count * view->itemsize) {
        PyErr_Format(PyExc_ValueError, "_fastkin: %s must be a contiguous buffer of %zd '%c' items", what, count, fmt);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* make_arm(modified: int, params: buffer of doubles, sources: tuple of 7 (address, is_f32)) -> capsule.
 * params = n, alpha[n], a[n], d[n], offset[n], lower[n], upper[n], tool[16] (row-major), the
 * float64 values of the 7 source buffers (contiguous CPU tensors, checked by the caller). */
static PyObject *py_make_arm(PyObject *self, PyObject *args)
{
    int modified;
    Py_buffer b;
    PyObject *srcs;
    if (!PyArg_ParseTuple(args, "iy*O!", &modified, &b, &PyTuple_Type, &srcs)) return NULL;
    const double *v = (const double *)b.buf;
    Py_ssize_t cnt = b.len / (Py_ssize_t)sizeof(double);
    int n = cnt > 0 ? (int)v[0] : 0;
    if (n < 1 || n > MAXJ || cnt != 1 + 6 * n + 16 || PyTuple_GET_SIZE(srcs) != NSRC) {
        PyBuffer_Release(&b);
        PyErr_Format(PyExc_ValueError, "_fastkin.make_arm: need 1 to %d joints, 1 + 6 n + 16 parameters and %d sources",
                     MAXJ, NSRC);
        return NULL;
    }
    Arm *arm = (Arm *)PyMem_Calloc(1, sizeof(Arm));
    if (!arm) { PyBuffer_Release(&b); return PyErr_NoMemory(); }
    for (int k = 0; k < NSRC; k++) {
        PyObject *t = PyTuple_GET_ITEM(srcs, k);
        if (!PyArg_ParseTuple(t, "np", (Py_ssize_t *)&arm->src[k], &arm->src_f32[k])) {
            PyMem_Free(arm); PyBuffer_Release(&b); return NULL;
        }
    }
    arm->n = n;
    arm->modified = modified;
    memcpy(arm->raw, v + 1, sizeof(double) * (6 * n + 16));
    const double *al = v + 1, *a = al + n, *d = a + n, *off = d + n, *lo = off + n, *hi = lo + n, *tool = hi + n;
    for (int i = 0; i < n; i++) {
        /* +-90 deg twists exactly (dh.py folds them into column swaps) */
        if (fabs(al[i] - HALF_PI) < 1e-15) { arm->ca[i] = 0.0; arm->sa[i] = 1.0; }
        else if (fabs(al[i] + HALF_PI) < 1e-15) { arm->ca[i] = 0.0; arm->sa[i] = -1.0; }
        else { arm->ca[i] = cos(al[i]); arm->sa[i] = sin(al[i]); }
        arm->a[i] = a[i]; arm->d[i] = d[i]; arm->off[i] = off[i]; arm->lo[i] = lo[i]; arm->hi[i] = hi[i];
    }
    memcpy(arm->tool, tool, 16 * sizeof(double));
    static const double eye[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
    arm->has_tool = memcmp(arm->tool, eye, sizeof eye) != 0;
    PyBuffer_Release(&b);
    return PyCapsule_New(arm, ARM_CAPSULE, arm_free);
}

/* 1 if the robot's buffers (addresses in the tuple `ptrs`, as when the arm was made) still hold
 * the values the arm was made from; 0 if not (the caller rebuilds), -1 on error. The addresses
 * are compared before anything is read, so memory the arm was not made from is never touched. */
static int fresh(const Arm *arm, PyObject *ptrs)
{
    if (!PyTuple_Check(ptrs) || PyTuple_GET_SIZE(ptrs) != NSRC) {
        PyErr_SetString(PyExc_TypeError, "_fastkin: ptrs must be a tuple of 7 addresses");
        return -1;
    }
    for (int k = 0; k < NSRC; k++) {
        void *p = PyLong_AsVoidPtr(PyTuple_GET_ITEM(ptrs, k));
        if (p == NULL && PyErr_Occurred()) return -1;
        if (p != arm->src[k]) return 0;
    }
    const int n = arm->n;
    const double *r = arm->raw;
    for (int k = 0; k < NSRC; k++) {
        const int len = k < 6 ? n : 16;
        if (arm->src_f32[k]) {
            const float *f = (const float *)arm->src[k];
            for (int i = 0; i < len; i++) if ((double)f[i] != r[i]) return 0;
        } else if (memcmp(arm->src[k], r, sizeof(double) * len) != 0) {
            return 0;
        }
        r += len;
    }
    return 1;
}

/* kin(arm, ptrs, q_addr: int, q_is_f32: int, B: int, T_out: buffer or None, J_out: buffer or None)
 * -> True, or False (nothing computed) when the arm is stale (see fresh).
 * q_addr is the address of B x n contiguous joint angles (float64, or float32 if q_is_f32),
 * checked by the caller (fast.py); the outputs are buffers of the same float type. */
static PyObject *py_kin(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) { PyErr_SetString(PyExc_TypeError, "_fastkin.kin takes 7 arguments"); return NULL; }
    const Arm *arm = get_arm(args[0]);
    if (!arm) return NULL;
    const int ok = fresh(arm, args[1]);
    if (ok < 0) return NULL;
    if (!ok) Py_RETURN_FALSE;
    args++;
    const void *qp = PyLong_AsVoidPtr(args[1]);
    const int f32 = PyObject_IsTrue(args[2]);
    const Py_ssize_t B = PyLong_AsSsize_t(args[3]);
    if (PyErr_Occurred()) return NULL;
    const int n = arm->n;
    const char fmt = f32 ? 'f' : 'd';
    Py_buffer bt = {0}, bj = {0};
    const int want_T = args[4] != Py_None, want_J = args[5] != Py_None;
    if (want_T && get_buf(args[4], &bt, 1, fmt, B * 16, "T_out") < 0) return NULL;
    if (want_J && get_buf(args[5], &bj, 1, fmt, B * 6 * n, "J_out") < 0) { if (want_T) PyBuffer_Release(&bt); return NULL; }
    double qd[MAXJ], T[16], J[6 * MAXJ];
    for (Py_ssize_t b = 0; b < B; b++) {
        if (f32) for (int i = 0; i < n; i++) qd[i] = ((const float *)qp)[b * n + i];
        else memcpy(qd, (const double *)qp + b * n, sizeof(double) * n);
        if (!f32) {
            kin(arm, qd, want_T ? (double *)bt.buf + 16 * b : NULL, want_J ? (double *)bj.buf + 6 * n * b : NULL);
        } else {
            kin(arm, qd, want_T ? T : NULL, want_J ? J : NULL);
            if (want_T) for (int k = 0; k < 16; k++) ((float *)bt.buf)[16 * b + k] = (float)T[k];
            if (want_J) for (int k = 0; k < 6 * n; k++) ((float *)bj.buf)[6 * n * b + k] = (float)J[k];
        }
    }
    if (want_T) PyBuffer_Release(&bt);
    if (want_J) PyBuffer_Release(&bj);
    Py_RETURN_TRUE;
}

/* check(goal_addr, G, is_pose, q0_addr, q0_count) -> (n_nonfinite, n_not_rigid, q0_nonfinite):
 * lm.check_target's tests on float64 goals (G x 16 or G x 3 at goal_addr), rigidity within 1e-4
 * as there, and whether any of the q0_count float64 warm-start values (at q0_addr) is not finite. */
static PyObject *py_check(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) { PyErr_SetString(PyExc_TypeError, "_fastkin.check takes 5 arguments"); return NULL; }
    const double *g = (const double *)PyLong_AsVoidPtr(args[0]);
    const Py_ssize_t G = PyLong_AsSsize_t(args[1]);
    const int is_pose = PyObject_IsTrue(args[2]);
    const double *q0 = (const double *)PyLong_AsVoidPtr(args[3]);
    const Py_ssize_t nq0 = PyLong_AsSsize_t(args[4]);
    if (PyErr_Occurred()) return NULL;
    int q0_bad = 0;
    for (Py_ssize_t k = 0; q0 && k < nq0; k++) if (!isfinite(q0[k])) q0_bad = 1;
    const int m = is_pose ? 16 : 3;
    Py_ssize_t nonfinite = 0, bad = 0;
    for (Py_ssize_t k = 0; k < G; k++) {
        const double *t = g + k * m;
        int fin = 1;
        for (int i = 0; i < m; i++) if (!isfinite(t[i])) fin = 0;
        if (!fin) { nonfinite++; continue; }
        if (!is_pose) continue;
        double ortho = 0.0;
        for (int r = 0; r < 3; r++)
            for (int c = 0; c < 3; c++) {
                double s = 0.0;
                for (int i = 0; i < 3; i++) s += t[4 * i + r] * t[4 * i + c];
                ortho = fmax(ortho, fabs(s - (r == c ? 1.0 : 0.0)));
            }
        /* det = (col0 x col1) . col2 */
        const double c0[3] = {t[0], t[4], t[8]}, c1[3] = {t[1], t[5], t[9]}, c2[3] = {t[2], t[6], t[10]};
        const double det = (c0[1] * c1[2] - c0[2] * c1[1]) * c2[0] + (c0[2] * c1[0] - c0[0] * c1[2]) * c2[1]
                         + (c0[0] * c1[1] - c0[1] * c1[0]) * c2[2];
        const double bottom = fmax(fmax(fabs(t[12]), fabs(t[13])), fmax(fabs(t[14]), fabs(t[15] - 1.0)));
        if (ortho > 1e-4 || det < 0 || bottom > 1e-4) bad++;
    }
    return Py_BuildValue("nni", nonfinite, bad, q0_bad);
}

/* ik(arm, ptrs, goals_addr, G, is_pose, q0_addr or 0, q0_stride (0: one q0 for all goals, n: one per goal),
 *    seed, opts tuple, q_out, conv_out, pe_out, re_out, iters_out, seeds_out)
 * goals: G x 16 (poses) or G x 3 (positions) float64; outputs: float64 G x n, bool G,
 * float64 G, float64 G, int64 G, int64 G. Returns True, or False (nothing solved) if the arm is stale. */
static PyObject *py_ik(PyObject *self, PyObject *args)
{
    PyObject *cap, *ptrs, *qo, *co, *po, *ro, *io, *so;
    Py_ssize_t goals_addr, q0_addr, G, q0_stride;
    int is_pose;
    unsigned long long seed;
    IKOpts o;
    if (!PyArg_ParseTuple(args, "OOnnpnnK(dddddiipiip)OOOOOO", &cap, &ptrs, &goals_addr, &G, &is_pose, &q0_addr, &q0_stride,
                          &seed, &o.pos_tol, &o.rot_tol, &o.rot_weight, &o.lam_scale, &o.lam_min, &o.max_seeds,
                          &o.max_iter, &o.early_reseed, &o.refine_iters, &o.polish, &o.round_f32,
                          &qo, &co, &po, &ro, &io, &so))
        return NULL;
    const Arm *arm = get_arm(cap);
    if (!arm) return NULL;
    const int ok = fresh(arm, ptrs);
    if (ok < 0) return NULL;
    if (!ok) Py_RETURN_FALSE;
    const int n = arm->n;
    Py_buffer bq, bc, bp, br, bi, bs;
    if (get_buf(qo, &bq, 1, 'd', G * n, "q_out") < 0) return NULL;
    if (get_buf(co, &bc, 1, '?', G, "conv_out") < 0) { PyBuffer_Release(&bq); return NULL; }
    if (get_buf(po, &bp, 1, 'd', G, "pe_out") < 0) { PyBuffer_Release(&bq); PyBuffer_Release(&bc); return NULL; }
    if (get_buf(ro, &br, 1, 'd', G, "re_out") < 0) { PyBuffer_Release(&bq); PyBuffer_Release(&bc); PyBuffer_Release(&bp); return NULL; }
    if (get_buf(io, &bi, 1, 'q', G, "iters_out") < 0) {
        PyBuffer_Release(&bq); PyBuffer_Release(&bc); PyBuffer_Release(&bp); PyBuffer_Release(&br); return NULL;
    }
    if (get_buf(so, &bs, 1, 'q', G, "seeds_out") < 0) {
        PyBuffer_Release(&bq); PyBuffer_Release(&bc); PyBuffer_Release(&bp); PyBuffer_Release(&br); PyBuffer_Release(&bi);
        return NULL;
    }
    Rng rng;
    rng_seed(&rng, (uint64_t)seed);
    const double *goals = (const double *)goals_addr;
    const double *q0 = (const double *)q0_addr;
    const int m = is_pose ? 16 : 3;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < G; k++) {
        ((char *)bc.buf)[k] = (char)ik_one(arm, goals + k * m, is_pose, q0 ? q0 + k * q0_stride : NULL, &o, &rng,
                                           (double *)bq.buf + k * n, (double *)bp.buf + k, (double *)br.buf + k,
                                           (int64_t *)bi.buf + k, (int64_t *)bs.buf + k);
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&bq); PyBuffer_Release(&bc); PyBuffer_Release(&bp);
    PyBuffer_Release(&br); PyBuffer_Release(&bi); PyBuffer_Release(&bs);
    Py_RETURN_TRUE;
}

static PyMethodDef methods[] = {
    {"make_arm", py_make_arm, METH_VARARGS, "make_arm(modified, params, sources) -> arm capsule"},
    {"kin", (PyCFunction)(void (*)(void))py_kin, METH_FASTCALL, "kin(arm, ptrs, q_addr, q_is_f32, B, T_out, J_out) -> fresh"},
    {"check", (PyCFunction)(void (*)(void))py_check, METH_FASTCALL, "check(goal_addr, G, is_pose, q0_addr, q0_count) -> (nonfinite, not_rigid, q0_nonfinite)"},
    {"ik", py_ik, METH_VARARGS, "ik(arm, ptrs, goals_addr, G, is_pose, q0_addr, q0_stride, seed, opts, outputs...) -> fresh"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moddef = {
    PyModuleDef_HEAD_INIT, "_fastkin",
    "Small-batch DH FK, Jacobian and LM IK in C (used by dhlearn.kinematics.fast).", -1, methods,
};

PyMODINIT_FUNC PyInit__fastkin(void)
{
    PyObject *m = PyModule_Create(&moddef);
    if (m) PyModule_AddIntConstant(m, "MAX_JOINTS", MAXJ);
    return m;
}
