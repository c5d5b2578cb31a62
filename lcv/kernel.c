/* The law in C: lcv.lean's Row and Law.reference_command, line for line, for the batch engine's
 * rows (lcv_commands), one robot's view (lcv_command_view) and one robot's lockstep tick, read
 * from its bytes and answered with the Command's (lcv_answer_tick).
 *
 * The batch engine's numpy law (lcv.law, lcv.measures) makes some hundred numpy calls per update
 * level whatever the batch size; this file computes the same commands row by row, in the same IEEE
 * operations in the same order as lcv.lean (sums left to right, lcv.exact's powers and atan2, the
 * same guards), so every row is bitwise the lean law's and so the numpy law's.
 * tests/test_kernel.py holds the three equal over random and degenerate states, and fails if one
 * measure changes here alone. Built by lcv/kernel.py with -std=c99 -ffp-contract=off (no fused
 * multiply-add, no fast math): + - * / and sqrt then round as IEEE 754 says on every machine.
 *
 * Units: metres, metres per second, radians; world frame. Arrays are addressed by element strides.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* The measurement names, in the order of the enums below: lcv/kernel.py reads them from here. */
const char lcv_scalar_names[] =
    "one neighbour_count same_group_count other_group_count origin_distance goal_distance speed "
    "closest_point_counter nn_distance other_centroid_distance mean_neighbour_speed "
    "nn_origin_distance_gap nn_bearing_gap";
const char lcv_vector_names[] =
    "nn_unit centroid_unit same_centroid_unit other_centroid_unit origin_unit goal_unit velocity "
    "closest_point_unit heading_unit neighbour_velocity_unit weighted_points_unit";

enum { S_ONE, S_NEIGHBOUR_COUNT, S_SAME_GROUP_COUNT, S_OTHER_GROUP_COUNT, S_ORIGIN_DISTANCE,
       S_GOAL_DISTANCE, S_SPEED, S_CLOSEST_POINT_COUNTER, S_NN_DISTANCE, S_OTHER_CENTROID_DISTANCE,
       S_MEAN_NEIGHBOUR_SPEED, S_NN_ORIGIN_DISTANCE_GAP, S_NN_BEARING_GAP };
enum { V_NN_UNIT, V_CENTROID_UNIT, V_SAME_CENTROID_UNIT, V_OTHER_CENTROID_UNIT, V_ORIGIN_UNIT,
       V_GOAL_UNIT, V_VELOCITY, V_CLOSEST_POINT_UNIT, V_HEADING_UNIT, V_NEIGHBOUR_VELOCITY_UNIT,
       V_WEIGHTED_POINTS_UNIT };

#define MIN_DISTANCE_M 1e-6 /* lcv.lean.MIN_DISTANCE_M */
#define MAX_TERMS 64        /* scalars and vectors per controller */
const int lcv_max_terms = MAX_TERMS; /* lcv/kernel.py reads it and checks each controller */

typedef struct { double x, y; } vec;

/* --- lcv.lean's helpers ------------------------------------------------------------------------- */
static double norm(double x, double y) { return sqrt(x * x + y * y); }

static vec unit(double x, double y) {
    double n = norm(x, y);
    double d = n > 0.0 ? n : 1.0;
    vec u = {x / d, y / d};
    return u;
}

/* numpy's maximum of a value and a floor: NaN stays NaN */
static double maximum(double x, double floor) { return (x != x || x > floor) ? x : floor; }

/* Python's float %: fmod, then the sign of the divisor (numpy's mod is the same, bit for bit) */
static double py_mod(double a, double b) {
    double m = fmod(a, b);
    if (m != 0.0) { /* NaN too, as Python's "if mod" */
        if ((b < 0) != (m < 0)) m += b;
    } else {
        m = copysign(0.0, b);
    }
    return m;
}

/* --- lcv.exact: powers as products and a square root; fdlibm's atan2 ---------------------------- */
static double ipow(double x, int k) { /* k >= 1, repeated squaring as lcv.exact._ipow */
    double result = 0.0;
    int have = 0;
    for (;;) {
        if (k & 1) {
            result = have ? result * x : x;
            have = 1;
        }
        k >>= 1;
        if (!k) return result;
        x = x * x;
    }
}

static double sqrt_float(double x) { return x >= 0.0 ? sqrt(x) : NAN; }

static double power(double x, int k, int half, int negative) {
    double r = 0.0;
    int have = 0;
    if (k) { r = ipow(x, k); have = 1; }
    if (half) {
        double s = sqrt_float(x);
        r = have ? r * s : s;
    }
    return negative ? 1.0 / r : r;
}

static const double ATAN_HI[4] = {4.63647609000806093515e-01, 7.85398163397448278999e-01,
                                  9.82793723247329054082e-01, 1.57079632679489655800e+00};
static const double ATAN_LO[4] = {2.26987774529616870924e-17, 3.06161699786838301793e-17,
                                  1.39033110312309984516e-17, 6.12323399573676603587e-17};
static const double AT[11] = {3.33333333333329318027e-01, -1.99999999998764832476e-01,
                              1.42857142725034663711e-01, -1.11111104054623557880e-01,
                              9.09088713343650656196e-02, -7.69187620504482999495e-02,
                              6.66107313738753120669e-02, -5.83357013379057348645e-02,
                              4.97687799461593236017e-02, -3.65315727442169155270e-02,
                              1.62858201153657823623e-02};
#define PI_ 3.1415926535897931160e+00
#define PI_LO 1.2246467991473531772e-16
#define PI_2 1.5707963267948965580e+00
#define PI_4 7.8539816339744827900e-01
#define PI3_4 2.3561944901923448370e+00
#define HUGE_T 0x1p66  /* beyond it, atan(t) is pi/2 to the last bit */
#define TINY_T 0x1p-29 /* below it, atan(t) is t to the last bit */

static double poly(double x) {
    double z = x * x, w = z * z;
    double s1 = z * (AT[0] + w * (AT[2] + w * (AT[4] + w * (AT[6] + w * (AT[8] + w * AT[10])))));
    double s2 = w * (AT[1] + w * (AT[3] + w * (AT[5] + w * (AT[7] + w * AT[9]))));
    return s1 + s2;
}

static double atan_pos(double t) { /* t >= 0 or NaN */
    int i;
    double x;
    if (t != t) return t;
    if (t >= HUGE_T) return ATAN_HI[3] + ATAN_LO[3];
    if (t < 0.4375) return t < TINY_T ? t : t - t * poly(t);
    if (t < 0.6875) { i = 0; x = (2.0 * t - 1.0) / (2.0 + t); }
    else if (t < 1.1875) { i = 1; x = (t - 1.0) / (t + 1.0); }
    else if (t < 2.4375) { i = 2; x = (t - 1.5) / (1.0 + 1.5 * t); }
    else { i = 3; x = -1.0 / t; }
    return ATAN_HI[i] - ((x * poly(x) - ATAN_LO[i]) - x);
}

static double atan2_exact(double y, double x) {
    double z;
    if (x != x || y != y) return x + y;
    if (y == 0.0) return copysign(1.0, x) < 0.0 ? copysign(PI_, y) : y;
    if (x == 0.0) return copysign(PI_2, y);
    if (isinf(x)) {
        if (isinf(y)) return copysign(x > 0.0 ? PI_4 : PI3_4, y);
        return copysign(x > 0.0 ? 0.0 : PI_, y);
    }
    if (isinf(y)) return copysign(PI_2, y);
    z = atan_pos(fabs(y / x));
    if (x > 0.0) return y > 0.0 ? z : -z;
    return y > 0.0 ? PI_ - (z - PI_LO) : (z - PI_LO) - PI_;
}

/* --- one row: lcv.lean.Row ---------------------------------------------------------------------- */
typedef struct { double rx, ry, d, vx, vy; long g; } sensed_t;

typedef struct {
    double px, py, vx, vy;          /* own position [m], velocity [m/s] */
    long group;
    int has_goal;
    double gx, gy;                  /* goal [m] */
    double range, nn_default, no_other;
    const sensed_t *sensed;         /* sensed neighbours, in robot order */
    long n_sensed;
    const sensed_t *nearest;        /* the first nearest, NULL if none */
    long M;                         /* search points (x, y) and their counters */
    const double *points, *counters;
    long counter_stride;
} row_t;

typedef struct { vec rel; long count; } centroid_t;

static centroid_t centroid(const row_t *m, int which) { /* which: 0 all, 1 same group, 2 other */
    double tx = 0.0, ty = 0.0;
    long count = 0, k;
    centroid_t c;
    for (k = 0; k < m->n_sensed; k++) {
        const sensed_t *s = &m->sensed[k];
        if (which == 0 || (which == 1) == (s->g == m->group)) {
            tx += s->rx;
            ty += s->ry;
            count++;
        }
    }
    c.rel.x = tx / (double)(count > 1 ? count : 1);
    c.rel.y = ty / (double)(count > 1 ? count : 1);
    c.count = count;
    return c;
}

static vec nn_rel(const row_t *m) {
    vec r = {0.0, 0.0};
    if (m->nearest) { r.x = m->nearest->rx; r.y = m->nearest->ry; }
    return r;
}

static vec nn_pos(const row_t *m) {
    vec r = nn_rel(m), p = {m->px + r.x, m->py + r.y};
    return p;
}

typedef struct { vec rel; double counter; int any; } closest_t;

static closest_t closest_point(const row_t *m) {
    double best_d = INFINITY;
    long k, best = -1;
    vec best_rel = {0.0, 0.0};
    closest_t c = {{0.0, 0.0}, 0.0, 0};
    for (k = 0; k < m->M; k++) {
        double rx = m->points[2 * k] - m->px, ry = m->points[2 * k + 1] - m->py;
        double d = norm(rx, ry);
        if (d < m->range && d < best_d) { best_d = d; best = k; best_rel.x = rx; best_rel.y = ry; }
    }
    if (best >= 0) { c.rel = best_rel; c.counter = m->counters[best * m->counter_stride]; c.any = 1; }
    return c;
}

static double mean_neighbour_speed(const row_t *m) {
    double total = 0.0;
    long k;
    for (k = 0; k < m->n_sensed; k++) total += norm(m->sensed[k].vx, m->sensed[k].vy);
    return total / (double)(m->n_sensed > 1 ? m->n_sensed : 1);
}

static double nn_bearing_gap(const row_t *m) {
    vec n = nn_pos(m);
    double a = atan2_exact(n.y, n.x) - atan2_exact(m->py, m->px);
    return PI_ - py_mod(PI_ - a, 2.0 * PI_);
}

static double other_centroid_distance(const row_t *m) {
    centroid_t c = centroid(m, 2);
    return c.count > 0 ? norm(c.rel.x, c.rel.y) : m->no_other;
}

static double nn_origin_distance_gap(const row_t *m) {
    vec n = nn_pos(m);
    return norm(m->px, m->py) - norm(n.x, n.y);
}

static vec heading_unit(const row_t *m) {
    vec own = unit(m->vx, m->vy);
    double sx = 0.0, sy = 0.0;
    long k;
    for (k = 0; k < m->n_sensed; k++) {
        vec u = unit(m->sensed[k].vx, m->sensed[k].vy);
        sx += u.x;
        sy += u.y;
    }
    return unit(own.x + sx, own.y + sy);
}

static vec neighbour_velocity_unit(const row_t *m) {
    double sx = 0.0, sy = 0.0;
    long k;
    for (k = 0; k < m->n_sensed; k++) { sx += m->sensed[k].vx; sy += m->sensed[k].vy; }
    return unit(sx, sy);
}

static vec weighted_points_unit(const row_t *m) {
    double sx = 0.0, sy = 0.0;
    long k;
    for (k = 0; k < m->M; k++) {
        double rx = m->points[2 * k] - m->px, ry = m->points[2 * k + 1] - m->py;
        double c = m->counters[k * m->counter_stride];
        if (norm(rx, ry) < m->range) { sx += rx * c; sy += ry * c; }
    }
    return unit(sx, sy);
}

/* One scalar measurement of a row; one line per measurement (tests/test_kernel.py edits them). */
static double scalar(int id, const row_t *m) {
    switch (id) {
    case S_ONE: return 1.0;
    case S_NEIGHBOUR_COUNT: return (double)m->n_sensed;
    case S_SAME_GROUP_COUNT: return (double)centroid(m, 1).count;
    case S_OTHER_GROUP_COUNT: return (double)centroid(m, 2).count;
    case S_ORIGIN_DISTANCE: return norm(m->px, m->py);
    case S_GOAL_DISTANCE: return norm(m->gx - m->px, m->gy - m->py);
    case S_SPEED: return norm(m->vx, m->vy);
    case S_CLOSEST_POINT_COUNTER: return closest_point(m).counter;
    case S_NN_DISTANCE: return m->nearest ? m->nearest->d : m->nn_default;
    case S_OTHER_CENTROID_DISTANCE: return other_centroid_distance(m);
    case S_MEAN_NEIGHBOUR_SPEED: return mean_neighbour_speed(m);
    case S_NN_ORIGIN_DISTANCE_GAP: return m->nearest ? nn_origin_distance_gap(m) : 0.0;
    case S_NN_BEARING_GAP: return m->nearest ? nn_bearing_gap(m) : 0.0;
    }
    return NAN;
}

/* One vector measurement of a row; one line per measurement (tests/test_kernel.py edits them). */
static vec vector(int id, const row_t *m) {
    vec nan = {NAN, NAN};
    switch (id) {
    case V_NN_UNIT: return unit(nn_rel(m).x, nn_rel(m).y);
    case V_CENTROID_UNIT: return unit(centroid(m, 0).rel.x, centroid(m, 0).rel.y);
    case V_SAME_CENTROID_UNIT: return unit(centroid(m, 1).rel.x, centroid(m, 1).rel.y);
    case V_OTHER_CENTROID_UNIT: return unit(centroid(m, 2).rel.x, centroid(m, 2).rel.y);
    case V_ORIGIN_UNIT: return unit(-m->px, -m->py);
    case V_GOAL_UNIT: return unit(m->gx - m->px, m->gy - m->py);
    case V_VELOCITY: return (vec){m->vx, m->vy};
    case V_CLOSEST_POINT_UNIT: return unit(closest_point(m).rel.x, closest_point(m).rel.y);
    case V_HEADING_UNIT: return heading_unit(m);
    case V_NEIGHBOUR_VELOCITY_UNIT: return neighbour_velocity_unit(m);
    case V_WEIGHTED_POINTS_UNIT: return weighted_points_unit(m);
    }
    return nan;
}

/* --- the law: lcv.lean.Law.reference_command ---------------------------------------------------- */
typedef struct {
    int n_scalars, n_vectors;
    const int *of_start;       /* (n_scalars + 1): scalar i multiplies of[of_start[i]:of_start[i+1]] */
    const int *of;             /* scalar measurement ids */
    const double *gain, *scale;
    const int *kind;           /* 0: no power, 1: clamped inverse power, 2: power */
    const int *pw_k, *pw_half, *pw_negative;
    const int *vector_of, *perp;
    double law_gain, top;      /* the controller's gain; top speed [m/s] */
    int renormalise;
    int goal_stop;             /* stop within goal_tolerance [m] of the goal */
    double goal_tolerance;
} law_t;

/* Each measurement of a row, computed at most once (as lcv.lean's Row caches them). */
#define N_SCALAR_IDS (S_NN_BEARING_GAP + 1)
#define N_VECTOR_IDS (V_WEIGHTED_POINTS_UNIT + 1)
typedef struct {
    double s[N_SCALAR_IDS];
    vec v[N_VECTOR_IDS];
    unsigned char have_s[N_SCALAR_IDS], have_v[N_VECTOR_IDS];
} memo_t;

static double scalar_of(int id, const row_t *m, memo_t *memo) {
    if (!memo->have_s[id]) { memo->s[id] = scalar(id, m); memo->have_s[id] = 1; }
    return memo->s[id];
}

static vec vector_of(int id, const row_t *m, memo_t *memo) {
    if (!memo->have_v[id]) { memo->v[id] = vector(id, m); memo->have_v[id] = 1; }
    return memo->v[id];
}

static vec command(const law_t *law, const row_t *m, const double *P, long Ps_i, long Ps_k) {
    double S[MAX_TERMS], vx = 0.0, vy = 0.0;
    int i, j, k;
    memo_t memo;
    memset(memo.have_s, 0, sizeof memo.have_s);
    memset(memo.have_v, 0, sizeof memo.have_v);
    for (i = 0; i < law->n_scalars; i++) {
        double x = scalar_of(law->of[law->of_start[i]], m, &memo);
        for (k = law->of_start[i] + 1; k < law->of_start[i + 1]; k++) x = x * scalar_of(law->of[k], m, &memo);
        if (law->scale[i] != 1.0) x = law->scale[i] * x;
        if (law->kind[i] == 1)
            x = power(maximum(x, MIN_DISTANCE_M), law->pw_k[i], law->pw_half[i], law->pw_negative[i]);
        else if (law->kind[i] == 2)
            x = power(x, law->pw_k[i], law->pw_half[i], law->pw_negative[i]);
        S[i] = law->gain[i] != 1.0 ? law->gain[i] * x : x;
    }
    for (j = 0; j < law->n_vectors; j++) {
        vec u = vector_of(law->vector_of[j], m, &memo);
        double ux = law->perp[j] ? u.y : u.x, uy = law->perp[j] ? -u.x : u.y;
        double c = P[j * Ps_i] * S[0];
        for (k = 1; k < law->n_scalars; k++) c += P[j * Ps_i + k * Ps_k] * S[k];
        if (j == 0) { vx = c * ux; vy = c * uy; }
        else { vx += c * ux; vy += c * uy; }
    }
    if (law->law_gain != 1.0) { vx = law->law_gain * vx; vy = law->law_gain * vy; }
    if (law->renormalise) {
        vec u = unit(vx, vy);
        vx = law->top * u.x;
        vy = law->top * u.y;
    } else {
        double f = law->top / maximum(norm(vx, vy), law->top);
        vx = vx * f;
        vy = vy * f;
    }
    {
        vec v = {(isfinite(vx) ? vx : 0.0) + 0.0, (isfinite(vy) ? vy : 0.0) + 0.0};
        if (law->goal_stop && m->has_goal && scalar_of(S_GOAL_DISTANCE, m, &memo) <= law->goal_tolerance) {
            v.x = 0.0;
            v.y = 0.0;
        }
        return v;
    }
}

/* Fill a row's sensed neighbours and its nearest: of the n candidates (positions cp, velocities cv
 * with element strides (c1, c2) and (v1, v2) between candidates and coordinates, groups cg), every
 * one but ``skip`` (-1: none) strictly within range, in candidate order (lcv.lean.Row.sensed and
 * Row.nearest). ``buf`` holds n entries. */
static void sense(row_t *m, sensed_t *buf, long n, const double *cp, long c1, long c2, const double *cv,
                  long v1, long v2, const long *cg, long skip) {
    long k, count = 0;
    double range = m->range;
    for (k = 0; k < n; k++) { /* lcv.lean.Row.sensed */
        double rx = cp[k * c1] - m->px;
        if (-range < rx && rx < range && k != skip) {
            double ry = cp[k * c1 + c2] - m->py;
            double d = sqrt(rx * rx + ry * ry);
            if (d < range) {
                sensed_t *t = &buf[count++];
                t->rx = rx;
                t->ry = ry;
                t->d = d;
                t->vx = cv[k * v1];
                t->vy = cv[k * v1 + v2];
                t->g = cg[k];
            }
        }
    }
    m->sensed = buf;
    m->n_sensed = count;
    m->nearest = NULL;
    for (k = 0; k < count; k++) /* lcv.lean.Row.nearest: the first on ties */
        if (!m->nearest || buf[k].d < m->nearest->d) m->nearest = &buf[k];
}

/* The commands of robots J in every row of a state, as the batch engine's view has them: every
 * other robot a candidate, in robot order.
 *   pos, vel: (B, N, 2) with element strides s[3]; group: (N,); goals: (N, 2) C order or NULL;
 *   points: (M, 2) C order; counters: (B, M) with strides cs[2] (M = 0: none);
 *   P: (B, n_vectors, n_scalars) with strides Ps[3] (0 to share one);
 *   out: (B, nJ, 2) C order [m/s].
 * Returns 0, or -1 if out of memory (nothing is written then). */
int lcv_commands(const law_t *law, long B, long N, const long *J, long nJ,
                 const double *pos, const long *s, const double *vel, const long *vs,
                 const long *group, const double *goals, double range, double nn_default,
                 double no_other, long M, const double *points, const double *counters,
                 const long *cs, const double *P, const long *Ps, double *out) {
    sensed_t *sensed = malloc(sizeof(sensed_t) * (size_t)(N > 0 ? N : 1));
    long b, jj;
    if (!sensed) return -1;
    for (b = 0; b < B; b++) {
        const double *pb = pos + b * s[0], *vb = vel + b * vs[0];
        for (jj = 0; jj < nJ; jj++) {
            long i = J[jj];
            row_t m;
            vec v;
            m.px = pb[i * s[1]];
            m.py = pb[i * s[1] + s[2]];
            m.vx = vb[i * vs[1]];
            m.vy = vb[i * vs[1] + vs[2]];
            m.group = group[i];
            m.has_goal = goals != NULL;
            m.gx = goals ? goals[2 * i] : 0.0;
            m.gy = goals ? goals[2 * i + 1] : 0.0;
            m.range = range;
            m.nn_default = nn_default;
            m.no_other = no_other;
            sense(&m, sensed, N, pb, s[1], s[2], vb, vs[1], vs[2], group, i);
            m.M = M;
            m.points = points;
            m.counters = M ? counters + b * cs[0] : NULL;
            m.counter_stride = M ? cs[1] : 0;
            v = command(law, &m, P + b * Ps[0], Ps[1], Ps[2]);
            out[2 * (b * nJ + jj)] = v.x;
            out[2 * (b * nJ + jj) + 1] = v.y;
        }
    }
    free(sensed);
    return 0;
}

/* The command of one robot from what it senses: lcv.lean.Law.command of an lcv.lean.View.
 *   px, py, vx, vy: its position [m] and velocity [m/s]; group: its group; its goal (gx, gy) [m]
 *   if has_goal; n candidates: nb_pos, nb_vel (n, 2) C order, nb_group (n,); skip: the candidate
 *   to leave out (the robot itself in a whole snapshot), -1 for none;
 *   points: (M, 2) C order, counters (M,) (M = 0: none); P: (n_vectors, n_scalars) C order;
 *   out: (2,) [m/s].
 * Returns 0, or -1 if out of memory (nothing is written then). */
int lcv_command_view(const law_t *law, double px, double py, double vx, double vy, long group, int has_goal,
                     double gx, double gy, long n, const double *nb_pos, const double *nb_vel,
                     const long *nb_group, long skip, double range, double nn_default, double no_other,
                     long M, const double *points, const double *counters, const double *P, double *out) {
    sensed_t stack[128], *sensed = n <= 128 ? stack : malloc(sizeof(sensed_t) * (size_t)n);
    row_t m;
    vec v;
    if (!sensed) return -1;
    m.px = px;
    m.py = py;
    m.vx = vx;
    m.vy = vy;
    m.group = group;
    m.has_goal = has_goal;
    m.gx = has_goal ? gx : 0.0;
    m.gy = has_goal ? gy : 0.0;
    m.range = range;
    m.nn_default = nn_default;
    m.no_other = no_other;
    sense(&m, sensed, n, nb_pos, 2, 1, nb_vel, 2, 1, nb_group, skip);
    m.M = M;
    m.points = points;
    m.counters = M ? counters : NULL;
    m.counter_stride = M ? 1 : 0;
    v = command(law, &m, P, law->n_scalars, 1);
    out[0] = v.x;
    out[1] = v.y;
    if (sensed != stack) free(sensed);
    return 0;
}

/* --- one lockstep tick, read and answered: lcv.wire's decode of a Tick, then the law ---------------
 * A reader of the msgpack bytes lcv.wire.encode writes for a Tick to every robot (robots: nil, no
 * environment arrays): {"schema": lcv.wire.SCHEMA, "type": "tick", "episode": str, "tick": uint,
 * "robots": nil, "pos": {"shape": [N, 2], "f8": bin}, "vel": {...}, "env": {}}, in that order.
 * It accepts less than lcv.wire.decode, never more: any other layout, type, size, a value that
 * is not finite, trailing bytes, another episode or another robot count is "not read here", and
 * the agent decodes the payload in Python (which names what is wrong). tests/test_kernel.py holds
 * the two to the same answers over mutated payloads. */
typedef struct { const unsigned char *p, *end; } reader_t;

static int rd_byte(reader_t *r, unsigned *b) {
    if (r->p >= r->end) return 0;
    *b = *r->p++;
    return 1;
}

static int rd_be(reader_t *r, int n, unsigned long long *v) { /* n big-endian bytes */
    int k;
    if (r->end - r->p < n) return 0;
    for (*v = 0, k = 0; k < n; k++) *v = (*v << 8) | r->p[k];
    r->p += n;
    return 1;
}

/* The length after head byte b of a str8/16/32 (first = 0xd9) or bin8/16/32 (first = 0xc4), if
 * the payload holds that many bytes more. */
static int rd_len(reader_t *r, unsigned b, unsigned first, unsigned long long *len) {
    return b >= first && b < first + 3 && rd_be(r, 1 << (b - first), len)
           && (unsigned long long)(r->end - r->p) >= *len;
}

static int rd_str(reader_t *r, const unsigned char **s, long *n) { /* fixstr, str8/16/32 */
    unsigned b;
    unsigned long long len;
    if (!rd_byte(r, &b)) return 0;
    if ((b & 0xe0) == 0xa0) {
        len = b & 0x1f;
        if ((unsigned long long)(r->end - r->p) < len) return 0;
    } else if (!rd_len(r, b, 0xd9, &len)) return 0;
    *s = r->p;
    *n = (long)len;
    r->p += len;
    return 1;
}

static int rd_is(reader_t *r, const char *want, long want_len) { /* a str equal to want */
    const unsigned char *s;
    long n;
    return rd_str(r, &s, &n) && n == want_len && memcmp(s, want, (size_t)n) == 0;
}

#define RD_KEY(r, k) rd_is(r, k, (long)sizeof(k) - 1)

static int rd_uint(reader_t *r, unsigned long long *v) { /* positive fixint, uint8..64 */
    unsigned b;
    if (!rd_byte(r, &b)) return 0;
    if (b <= 0x7f) { *v = b; return 1; }
    if (b >= 0xcc && b <= 0xcf) return rd_be(r, 1 << (b - 0xcc), v);
    return 0;
}

/* {"shape": [N, 2], "f8": bin of 16 N bytes}: the N x 2 values, little-endian, into out. */
static int rd_array(reader_t *r, long N, double *out) {
    unsigned b;
    unsigned long long s0, s1, len;
    long k;
    if (!rd_byte(r, &b) || b != 0x82 || !RD_KEY(r, "shape") || !rd_byte(r, &b) || b != 0x92) return 0;
    if (!rd_uint(r, &s0) || !rd_uint(r, &s1) || s0 != (unsigned long long)N || s1 != 2) return 0;
    if (!RD_KEY(r, "f8") || !rd_byte(r, &b) || !rd_len(r, b, 0xc4, &len) || len != 16 * (unsigned long long)N)
        return 0;
    for (k = 0; k < 2 * N; k++) {
        unsigned long long bits = 0;
        int j;
        double x;
        for (j = 7; j >= 0; j--) bits = (bits << 8) | r->p[8 * k + j];
        memcpy(&x, &bits, sizeof x);
        if (!isfinite(x)) return 0;
        out[k] = x;
    }
    r->p += len;
    return 1;
}

/* --- the answer, written as lcv.wire.encode writes a Command (msgpack-python's choices) ----------- */
typedef struct { unsigned char *p, *end; } writer_t;

static int wr_bytes(writer_t *w, const void *b, long n) {
    if (w->end - w->p < n) return 0;
    memcpy(w->p, b, (size_t)n);
    w->p += n;
    return 1;
}

static int wr_be(writer_t *w, unsigned head, int n, unsigned long long v) { /* a head byte, n big-endian bytes */
    unsigned char b[9];
    int k;
    b[0] = (unsigned char)head;
    for (k = 0; k < n; k++) b[1 + k] = (unsigned char)(v >> (8 * (n - 1 - k)));
    return wr_bytes(w, b, 1 + n);
}

static int wr_str(writer_t *w, const char *s, long n) { /* fixstr, str8, str16, str32 */
    int ok = n < 32 ? wr_be(w, 0xa0 | (unsigned)n, 0, 0) : n < 256 ? wr_be(w, 0xd9, 1, (unsigned long long)n)
             : n < 65536 ? wr_be(w, 0xda, 2, (unsigned long long)n) : wr_be(w, 0xdb, 4, (unsigned long long)n);
    return ok && wr_bytes(w, s, n);
}

#define WR_KEY(w, k) wr_str(w, k, (long)sizeof(k) - 1)

static int wr_uint(writer_t *w, unsigned long long v) { /* the smallest of fixint, uint8..64 */
    return v < 128 ? wr_be(w, (unsigned)v, 0, 0) : v < 256 ? wr_be(w, 0xcc, 1, v) : v < 65536 ? wr_be(w, 0xcd, 2, v)
           : v < 4294967296ULL ? wr_be(w, 0xce, 4, v) : wr_be(w, 0xcf, 8, v);
}

static int wr_f64(writer_t *w, double x) {
    unsigned long long bits;
    memcpy(&bits, &x, sizeof bits);
    return wr_be(w, 0xcb, 8, bits);
}

/* One robot's lockstep: what it answers every tick with, laid out once per episode and
 * controller by lcv/kernel.py (its ctypes twin, _TickContext, lists the same fields). */
typedef struct {
    const law_t *law;
    const long *group;        /* (N,) */
    const double *goals;      /* (N, 2) or NULL */
    const double *P;          /* (n_vectors, n_scalars) C order */
    double range, nn_default, no_other;
    long N, self;
    const char *episode;      /* the episode (UTF-8): the ticks' and the commands' */
    long episode_len;
    const char *id;           /* the robot's id (UTF-8) */
    long id_len;
    unsigned long long version; /* the parameter version its commands report */
    unsigned long long schema;  /* lcv.wire.SCHEMA: the ticks' it reads, the commands' it writes */
    unsigned char *command;   /* where the Command's bytes go, command_cap of them */
    long command_cap;
    /* the answer */
    double vx, vy, px, py;    /* the law's command [m/s], the robot's position [m] */
    unsigned long long tick;
    long command_len;         /* the Command for (vx, vy), encoded */
} tick_ctx_t;

/* Robot c->self's answer to one lockstep tick, from the payload's bytes: what lcv.wire.decode
 * then lcv.lean's law of its snapshot view give, and the Command lcv.wire.encode would write for
 * it with ``stamp`` [s] (the agent sends those bytes when the safety envelope leaves the command
 * as it is, and encodes its own otherwise). Returns 0 (answered), 1 (not read here: decode it in
 * Python), or -1 if out of memory. */
int lcv_answer_tick(tick_ctx_t *c, const unsigned char *payload, long size, double stamp) {
    reader_t r = {payload, payload + size};
    writer_t w = {c->command, c->command + c->command_cap};
    unsigned b;
    unsigned long long schema;
    long N = c->N, self = c->self;
    double stack[4 * 128], *pv = N <= 128 ? stack : malloc(sizeof(double) * 4 * (size_t)(N > 0 ? N : 1));
    double out[2];
    int ok, rc = 1;
    if (!pv) return -1;
    ok = N >= 1 && self >= 0 && self < N && rd_byte(&r, &b) && b == 0x88
         && RD_KEY(&r, "schema") && rd_uint(&r, &schema) && schema == c->schema
         && RD_KEY(&r, "type") && RD_KEY(&r, "tick")
         && RD_KEY(&r, "episode") && rd_is(&r, c->episode, c->episode_len)
         && RD_KEY(&r, "tick") && rd_uint(&r, &c->tick) && c->tick <= 0x7fffffffffffffffULL
         && RD_KEY(&r, "robots") && rd_byte(&r, &b) && b == 0xc0
         && RD_KEY(&r, "pos") && rd_array(&r, N, pv)
         && RD_KEY(&r, "vel") && rd_array(&r, N, pv + 2 * N)
         && RD_KEY(&r, "env") && rd_byte(&r, &b) && b == 0x80 && r.p == r.end;
    if (ok) {
        const double *p = pv, *v = pv + 2 * N;
        rc = lcv_command_view(c->law, p[2 * self], p[2 * self + 1], v[2 * self], v[2 * self + 1], c->group[self],
                              c->goals != NULL, c->goals ? c->goals[2 * self] : 0.0,
                              c->goals ? c->goals[2 * self + 1] : 0.0, N, p, v, c->group, self, c->range,
                              c->nn_default, c->no_other, 0, NULL, NULL, c->P, out);
    }
    if (ok && rc == 0) {
        c->vx = out[0];
        c->vy = out[1];
        c->px = pv[2 * self];
        c->py = pv[2 * self + 1];
        /* {"schema": lcv.wire.SCHEMA, "type": "command", "id", "episode", "tick", "vel", "version", "stamp",
           "realtime": false}: lcv.wire.Command's fields in order */
        ok = wr_be(&w, 0x89, 0, 0) && WR_KEY(&w, "schema") && wr_uint(&w, c->schema) && WR_KEY(&w, "type")
             && WR_KEY(&w, "command") && WR_KEY(&w, "id") && wr_str(&w, c->id, c->id_len)
             && WR_KEY(&w, "episode") && wr_str(&w, c->episode, c->episode_len)
             && WR_KEY(&w, "tick") && wr_uint(&w, c->tick) && WR_KEY(&w, "vel") && wr_be(&w, 0x92, 0, 0)
             && wr_f64(&w, out[0]) && wr_f64(&w, out[1]) && WR_KEY(&w, "version") && wr_uint(&w, c->version)
             && WR_KEY(&w, "stamp") && wr_f64(&w, stamp) && WR_KEY(&w, "realtime") && wr_be(&w, 0xc2, 0, 0);
        c->command_len = ok ? (long)(w.p - c->command) : 0;
        if (!ok) rc = 1; /* no room for the command (it never happens: the buffer fits) */
    }
    if (pv != stack) free(pv);
    return rc;
}
