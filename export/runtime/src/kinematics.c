/* Kinematics of the five-bar: fivebar_jax/model/kinematics.py and model/closed_form.py (held
 * to them to 1e-12 by tests/test_export_runtime.py). Loop closure B + L2 e2 + L3 e3 = P = A +
 * L5 e5 + L4 e4, A = (0, 0), B = (L1, 0), e_k = (cos theta_k, sin theta_k); sin(t_i - t_j) =
 * cross(e_j, e_i), cos(t_i - t_j) = dot(e_j, e_i). */
#include <math.h>

#include "fivebar/fivebar.h"
#include "internal.h"

static double cross2(const double a[2], const double b[2]) { return a[0] * b[1] - a[1] * b[0]; }
static double dot2(const double a[2], const double b[2]) { return a[0] * b[0] + a[1] * b[1]; }

/* Angle at a vertex between sides `adjacent` and r, with `opposite` the third side. */
static double triangle_angle(double adjacent, double opposite, double r)
{
    double c = (adjacent * adjacent + r * r - opposite * opposite) / (2.0 * adjacent * r);
    return atan2(sqrt(1.0 - c * c), c);
}

void fb_inverse_kinematics(const fb_model *m, const double xy[2], const int *mode, double th[2])
{
    const int *s = mode ? mode : m->working_mode;
    double l2 = m->lengths[1], l3 = m->lengths[2], l4 = m->lengths[3], l5 = m->lengths[4];
    double d2[2] = {xy[0] - m->lengths[0], xy[1] - 0.0};
    double d5[2] = {xy[0] - 0.0, xy[1] - 0.0};
    double r2 = sqrt(d2[0] * d2[0] + d2[1] * d2[1]);
    double r5 = sqrt(d5[0] * d5[0] + d5[1] * d5[1]);
    th[0] = atan2(d2[1], d2[0]) + (double)s[0] * triangle_angle(l2, l3, r2);
    th[1] = atan2(d5[1], d5[0]) + (double)s[1] * triangle_angle(l5, l4, r5);
}

void fb_knee_points(const fb_model *m, const double th[2], double c[2], double d[2])
{
    c[0] = m->lengths[0] + m->lengths[1] * cos(th[0]);
    c[1] = 0.0 + m->lengths[1] * sin(th[0]);
    d[0] = 0.0 + m->lengths[4] * cos(th[1]);
    d[1] = 0.0 + m->lengths[4] * sin(th[1]);
}

void fb__directions(const fb_model *m, const double th[2], fb__directions_t *d)
{
    double l1 = m->lengths[0], l2 = m->lengths[1], l3 = m->lengths[2], l4 = m->lengths[3];
    double l5 = m->lengths[4];
    double c[2], dd[2], dc[2], r2, a, h, inv_r2, inv_l3;
    d->e2[0] = cos(th[0]);
    d->e2[1] = sin(th[0]);
    d->e5[0] = cos(th[1]);
    d->e5[1] = sin(th[1]);
    /* circles of radius L4 about D and L3 about C: a = (L4^2 - L3^2 + |d|^2) / (2 L4),
     * e4 = (a d + sigma sqrt(|d|^2 - a^2) perp(d)) / |d|^2, e3 = (D + L4 e4 - C) / L3 */
    c[0] = l1 + l2 * d->e2[0];
    c[1] = l2 * d->e2[1];
    dd[0] = l5 * d->e5[0];
    dd[1] = l5 * d->e5[1];
    dc[0] = c[0] - dd[0];
    dc[1] = c[1] - dd[1];
    r2 = dot2(dc, dc);
    a = (l4 * l4 - l3 * l3 + r2) * (0.5 / l4);
    h = (double)m->assembly_mode * sqrt(r2 - a * a);
    inv_r2 = 1.0 / r2;
    d->e4[0] = (a * dc[0] - h * dc[1]) * inv_r2;
    d->e4[1] = (a * dc[1] + h * dc[0]) * inv_r2;
    inv_l3 = 1.0 / l3;
    d->e3[0] = (dd[0] + l4 * d->e4[0] - c[0]) * inv_l3;
    d->e3[1] = (dd[1] + l4 * d->e4[1] - c[1]) * inv_l3;
}

void fb_passive_angles(const fb_model *m, const double th[2], double th34[2])
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    th34[0] = atan2(d.e3[1], d.e3[0]);
    th34[1] = atan2(d.e4[1], d.e4[0]);
}

void fb_forward_kinematics(const fb_model *m, const double th[2], double xy[2])
{
    fb__directions_t d;
    double c[2], dk[2];
    fb__directions(m, th, &d);
    fb_knee_points(m, th, c, dk);
    xy[0] = dk[0] + m->lengths[3] * d.e4[0];
    xy[1] = dk[1] + m->lengths[3] * d.e4[1];
}

/* 1 / (L3 sin(t3 - t4)) and 1 / (L4 sin(t3 - t4)) with a single division */
static void passive_scales(const fb_model *m, const fb__directions_t *d, double *k3, double *k4)
{
    double inv_s34 = 1.0 / cross2(d->e4, d->e3);
    *k3 = inv_s34 * (1.0 / m->lengths[2]);
    *k4 = inv_s34 * (1.0 / m->lengths[3]);
}

void fb__passive_jacobian_d(const fb_model *m, const fb__directions_t *d, double jp[4])
{
    double l2 = m->lengths[1], l5 = m->lengths[4], k3, k4;
    passive_scales(m, d, &k3, &k4);
    jp[0] = l2 * cross2(d->e2, d->e4) * k3;
    jp[1] = -l5 * cross2(d->e5, d->e4) * k3;
    jp[2] = l2 * cross2(d->e2, d->e3) * k4;
    jp[3] = -l5 * cross2(d->e5, d->e3) * k4;
}

void fb_passive_jacobian(const fb_model *m, const double th[2], double jp[4])
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    fb__passive_jacobian_d(m, &d, jp);
}

void fb_jacobian(const fb_model *m, const double th[2], double j[4])
{
    fb__directions_t d;
    double s43, k2, k5;
    fb__directions(m, th, &d);
    s43 = cross2(d.e3, d.e4); /* sin(t4 - t3) */
    k2 = m->lengths[1] * cross2(d.e2, d.e3) / s43;
    k5 = m->lengths[4] * cross2(d.e5, d.e4) / s43;
    j[0] = k2 * d.e4[1];
    j[1] = -k5 * d.e3[1];
    j[2] = -k2 * d.e4[0];
    j[3] = k5 * d.e3[0];
}

void fb_inverse_jacobian(const fb_model *m, const double th[2], double ji[4])
{
    fb__directions_t d;
    double d2, d5;
    fb__directions(m, th, &d);
    d2 = m->lengths[1] * cross2(d.e2, d.e3);
    d5 = m->lengths[4] * cross2(d.e5, d.e4);
    ji[0] = d.e3[0] / d2;
    ji[1] = d.e3[1] / d2;
    ji[2] = d.e4[0] / d5;
    ji[3] = d.e4[1] / d5;
}

void fb__passive_bias_d(const fb_model *m, const fb__directions_t *d, double w2, double w3,
                        double w4, double w5, double bias[2])
{
    double l2 = m->lengths[1], l3 = m->lengths[2], l4 = m->lengths[3], l5 = m->lengths[4];
    double k3, k4;
    passive_scales(m, d, &k3, &k4);
    bias[0] = -(l2 * (w2 * w2) * dot2(d->e2, d->e4) + l3 * (w3 * w3) * dot2(d->e3, d->e4)
                - l5 * (w5 * w5) * dot2(d->e5, d->e4) - l4 * (w4 * w4))
              * k3;
    bias[1] = (l5 * (w5 * w5) * dot2(d->e5, d->e3) + l4 * (w4 * w4) * dot2(d->e4, d->e3)
               - l2 * (w2 * w2) * dot2(d->e2, d->e3) - l3 * (w3 * w3))
              * k4;
}

void fb_passive_acceleration_bias(const fb_model *m, const double th[2], const double w[2],
                                  double bias[2])
{
    fb__directions_t d;
    double jp[4];
    fb__directions(m, th, &d);
    fb__passive_jacobian_d(m, &d, jp);
    fb__passive_bias_d(m, &d, w[0], jp[0] * w[0] + jp[1] * w[1], jp[2] * w[0] + jp[3] * w[1],
                       w[1], bias);
}

void fb_inverse_acceleration_kinematics(const fb_model *m, const double xy[2],
                                        const double vxy[2], const double axy[2],
                                        double th[2], double w[2], double alpha[2])
{
    double l2 = m->lengths[1], l3 = m->lengths[2], l4 = m->lengths[3], l5 = m->lengths[4];
    double c[2], d[2], e2[2], e5[2], e3[2], e4[2], s32, s45, w3, w4;
    fb_inverse_kinematics(m, xy, NULL, th);
    fb_knee_points(m, th, c, d);
    e2[0] = cos(th[0]);
    e2[1] = sin(th[0]);
    e5[0] = cos(th[1]);
    e5[1] = sin(th[1]);
    e3[0] = (xy[0] - c[0]) / l3;
    e3[1] = (xy[1] - c[1]) / l3;
    e4[0] = (xy[0] - d[0]) / l4;
    e4[1] = (xy[1] - d[1]) / l4;
    s32 = cross2(e2, e3);
    s45 = cross2(e5, e4);
    w[0] = dot2(e3, vxy) / (l2 * s32);
    w[1] = dot2(e4, vxy) / (l5 * s45);
    w3 = dot2(e2, vxy) / (l3 * -s32);
    w4 = dot2(e5, vxy) / (l4 * -s45);
    alpha[0] = (dot2(axy, e3) + l2 * (w[0] * w[0]) * dot2(e2, e3) + l3 * (w3 * w3)) / (l2 * s32);
    alpha[1] = (dot2(axy, e4) + l5 * (w[1] * w[1]) * dot2(e5, e4) + l4 * (w4 * w4)) / (l5 * s45);
}

void fb__singularity_d(const fb__directions_t *d, double *type1, double *type2)
{
    double a = fabs(cross2(d->e2, d->e3));
    double b = fabs(cross2(d->e5, d->e4));
    /* jnp.minimum propagates NaN; so does this. */
    *type1 = (a != a || b != b) ? NAN : (a < b ? a : b);
    *type2 = fabs(cross2(d->e4, d->e3));
}

void fb_singularity_measures(const fb_model *m, const double th[2], double *type1,
                             double *type2)
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    fb__singularity_d(&d, type1, type2);
}
