/* Dynamics of the five-bar in q = (theta2, theta5): the model of closed_form.dynamics_terms and
 * friction.friction_torque, computed another way (per-body velocity Jacobians below, not the
 * lumped coefficients of closed_form.lumped_dynamics); tests/test_export_runtime.py holds the
 * two to 1e-12.
 *
 *   tau = M(q) alpha + C(q, w) w + g(q) + tau_friction(w),  M includes the armature.
 *
 * Body k (links 2, 3, 4, 5 and the payload point mass at P) has centre-of-mass velocity
 * col0_k w2 + col1_k w5, angular rate j0_k w2 + j1_k w5 and velocity-product accelerations
 * a_k (linear), aw_k (angular); then M_ij = sum m_k col_i . col_j + I_k j_i j_j,
 * C w_i = sum m_k col_i . a_k + I_k j_i aw_k, g_i = -sum m_k col_i . g_vec. */
#include <math.h>

#include "fivebar/fivebar.h"
#include "internal.h"

typedef struct {
    double mass, inertia;
    double col0[2], col1[2]; /* centre-of-mass velocity per unit w2, w5 */
    double j0, j1;           /* angular rate per unit w2, w5 */
    double a[2], aw;         /* velocity-product accelerations */
} body;

static double dot2(const double a[2], const double b[2]) { return a[0] * b[0] + a[1] * b[1]; }

/* a rotated by the angle with cosine c and sine s */
static void rotate(const double a[2], double c, double s, double out[2])
{
    out[0] = a[0] * c - a[1] * s;
    out[1] = a[0] * s + a[1] * c;
}

static void perp(const double a[2], double out[2])
{
    out[0] = -a[1];
    out[1] = a[0];
}

/* k1 v1 + k2 v2 (+ k3 v3) */
static void comb2(double k1, const double v1[2], double k2, const double v2[2], double out[2])
{
    int i;
    for (i = 0; i < 2; ++i) out[i] = k1 * v1[i] + k2 * v2[i];
}

static void comb3(double k1, const double v1[2], double k2, const double v2[2], double k3,
                  const double v3[2], double out[2])
{
    int i;
    for (i = 0; i < 2; ++i) out[i] = k1 * v1[i] + k2 * v2[i] + k3 * v3[i];
}

static void dynamics_terms_d(const fb_model *m, const fb__directions_t *d, const double w[2],
                             double mass_matrix[4], double cw[2], double g[2])
{
    double l2 = m->lengths[1], l3 = m->lengths[2], l5 = m->lengths[4];
    const double *r = m->com_distance, *beta = m->com_angle;
    double cb[4], sb[4], c2[2], c3[2], c4[2], c5[2], jp[4], b34[2];
    double n2[2], n3[2], n5[2], nc2[2], nc3[2], nc4[2], nc5[2];
    double w2 = w[0], w5 = w[1], w3, w4;
    double m00 = 0.0, m01 = 0.0, m11 = 0.0, cw2 = 0.0, cw5 = 0.0, g2 = 0.0, g5 = 0.0;
    body bodies[5];
    int k;

    for (k = 0; k < 4; ++k) {
        /* cos(0) = 1 and sin(0) = 0 exactly: skip the calls for the usual beta = 0 */
        cb[k] = beta[k] == 0.0 ? 1.0 : cos(beta[k]);
        sb[k] = beta[k] == 0.0 ? 0.0 : sin(beta[k]);
    }
    rotate(d->e2, cb[0], sb[0], c2);
    rotate(d->e3, cb[1], sb[1], c3);
    rotate(d->e4, cb[2], sb[2], c4);
    rotate(d->e5, cb[3], sb[3], c5);
    fb__passive_jacobian_d(m, d, jp);
    w3 = jp[0] * w2 + jp[1] * w5;
    w4 = jp[2] * w2 + jp[3] * w5;
    fb__passive_bias_d(m, d, w2, w3, w4, w5, b34);
    perp(d->e2, n2);
    perp(d->e3, n3);
    perp(d->e5, n5);
    perp(c2, nc2);
    perp(c3, nc3);
    perp(c4, nc4);
    perp(c5, nc5);

    /* link 2 */
    bodies[0].mass = m->mass[0];
    bodies[0].inertia = m->inertia[0];
    bodies[0].col0[0] = r[0] * nc2[0];
    bodies[0].col0[1] = r[0] * nc2[1];
    bodies[0].col1[0] = bodies[0].col1[1] = 0.0;
    bodies[0].j0 = 1.0;
    bodies[0].j1 = 0.0;
    bodies[0].a[0] = -r[0] * (w2 * w2) * c2[0];
    bodies[0].a[1] = -r[0] * (w2 * w2) * c2[1];
    bodies[0].aw = 0.0;
    /* link 3 */
    bodies[1].mass = m->mass[1];
    bodies[1].inertia = m->inertia[1];
    comb2(l2, n2, r[1] * jp[0], nc3, bodies[1].col0);
    bodies[1].col1[0] = r[1] * jp[1] * nc3[0];
    bodies[1].col1[1] = r[1] * jp[1] * nc3[1];
    bodies[1].j0 = jp[0];
    bodies[1].j1 = jp[1];
    comb3(-l2 * (w2 * w2), d->e2, r[1] * b34[0], nc3, -r[1] * (w3 * w3), c3, bodies[1].a);
    bodies[1].aw = b34[0];
    /* link 4 */
    bodies[2].mass = m->mass[2];
    bodies[2].inertia = m->inertia[2];
    bodies[2].col0[0] = r[2] * jp[2] * nc4[0];
    bodies[2].col0[1] = r[2] * jp[2] * nc4[1];
    comb2(l5, n5, r[2] * jp[3], nc4, bodies[2].col1);
    bodies[2].j0 = jp[2];
    bodies[2].j1 = jp[3];
    comb3(-l5 * (w5 * w5), d->e5, r[2] * b34[1], nc4, -r[2] * (w4 * w4), c4, bodies[2].a);
    bodies[2].aw = b34[1];
    /* link 5 */
    bodies[3].mass = m->mass[3];
    bodies[3].inertia = m->inertia[3];
    bodies[3].col0[0] = bodies[3].col0[1] = 0.0;
    bodies[3].col1[0] = r[3] * nc5[0];
    bodies[3].col1[1] = r[3] * nc5[1];
    bodies[3].j0 = 0.0;
    bodies[3].j1 = 1.0;
    bodies[3].a[0] = -r[3] * (w5 * w5) * c5[0];
    bodies[3].a[1] = -r[3] * (w5 * w5) * c5[1];
    bodies[3].aw = 0.0;
    /* payload point mass at P = C + L3 e3 */
    bodies[4].mass = m->payload_mass;
    bodies[4].inertia = 0.0;
    comb2(l2, n2, l3 * jp[0], n3, bodies[4].col0);
    bodies[4].col1[0] = l3 * jp[1] * n3[0];
    bodies[4].col1[1] = l3 * jp[1] * n3[1];
    bodies[4].j0 = 0.0;
    bodies[4].j1 = 0.0;
    comb3(-l2 * (w2 * w2), d->e2, l3 * b34[0], n3, -l3 * (w3 * w3), d->e3, bodies[4].a);
    bodies[4].aw = 0.0;

    for (k = 0; k < 5; ++k) {
        const body *b = &bodies[k];
        m00 = m00 + b->mass * dot2(b->col0, b->col0) + b->inertia * b->j0 * b->j0;
        m01 = m01 + b->mass * dot2(b->col0, b->col1) + b->inertia * b->j0 * b->j1;
        m11 = m11 + b->mass * dot2(b->col1, b->col1) + b->inertia * b->j1 * b->j1;
        cw2 = cw2 + b->mass * dot2(b->col0, b->a) + b->inertia * b->j0 * b->aw;
        cw5 = cw5 + b->mass * dot2(b->col1, b->a) + b->inertia * b->j1 * b->aw;
        g2 = g2 - b->mass * dot2(b->col0, m->gravity);
        g5 = g5 - b->mass * dot2(b->col1, m->gravity);
    }
    mass_matrix[0] = m00 + m->act.armature[0];
    mass_matrix[1] = m01;
    mass_matrix[2] = m01;
    mass_matrix[3] = m11 + m->act.armature[1];
    cw[0] = cw2;
    cw[1] = cw5;
    g[0] = g2;
    g[1] = g5;
}

void fb_dynamics_terms(const fb_model *m, const double th[2], const double w[2],
                       double mass_matrix[4], double cw[2], double g[2])
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    dynamics_terms_d(m, &d, w, mass_matrix, cw, g);
}

void fb_friction_torque(const fb_actuators *a, const double w[2], double tau[2])
{
    int j;
    for (j = 0; j < 2; ++j) {
        double x = w[j] / a->stribeck_velocity[j];
        double breakaway = a->coulomb[j] + a->stribeck_static[j] * exp(-(x * x));
        tau[j] = a->viscous[j] * w[j] + breakaway * tanh(w[j] / a->coulomb_smoothing[j]);
    }
}

void fb__inverse_dynamics_d(const fb_model *m, const fb__directions_t *d, const double w[2],
                            const double alpha[2], double tau[2])
{
    double mm[4], cw[2], g[2], f[2];
    int i;
    dynamics_terms_d(m, d, w, mm, cw, g);
    fb_friction_torque(&m->act, w, f);
    for (i = 0; i < 2; ++i)
        tau[i] = (mm[2 * i] * alpha[0] + mm[2 * i + 1] * alpha[1]) + cw[i] + g[i] + f[i];
}

void fb_inverse_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double alpha[2], double tau[2])
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    fb__inverse_dynamics_d(m, &d, w, alpha, tau);
}

void fb_forward_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double tau[2], double alpha[2])
{
    double mm[4], cw[2], g[2], f[2], rhs[2], inv_det;
    int i;
    fb_dynamics_terms(m, th, w, mm, cw, g);
    fb_friction_torque(&m->act, w, f);
    for (i = 0; i < 2; ++i)
        rhs[i] = tau[i] - cw[i] - g[i] - f[i];
    /* closed_form.solve2 (M symmetric) */
    inv_det = 1.0 / (mm[0] * mm[3] - mm[1] * mm[1]);
    alpha[0] = (mm[3] * rhs[0] - mm[1] * rhs[1]) * inv_det;
    alpha[1] = (mm[0] * rhs[1] - mm[1] * rhs[0]) * inv_det;
}
