/* The paper's circle reference: fivebar_jax/trajectories.circle (+ from_cartesian), operation for
 * operation. Counter-clockwise, starting at start_angle from rest; the angular rate rises from 0
 * to 2 pi / period along a quintic over `ramp` seconds. */
#include <math.h>

#include "fivebar/fivebar.h"

void fb_circle_paper(fb_circle *c)
{
    c->center[0] = 0.0775;
    c->center[1] = 0.350;
    c->diameter = 0.100;
    c->period = 4.0;
    c->ramp = 1.0;
    c->start_angle = -FB_PI / 2;
}

void fb_circle_reference(const fb_model *m, const fb_circle *c, double t, double th[2],
                         double w[2], double alpha[2])
{
    double r = 0.5 * c->diameter;
    double rate = 2.0 * FB_PI / c->period;
    double phi, dphi, ddphi, e[2], n[2], xy[2], vxy[2], axy[2];
    int k;
    if (c->ramp == 0.0) {
        phi = rate * t;
        dphi = rate + 0.0 * t;
        ddphi = 0.0 * t;
    } else {
        double tau = t / c->ramp;
        double tc = tau < 0.0 ? 0.0 : (tau > 1.0 ? 1.0 : tau); /* _min_jerk's clip */
        double tc2 = tc * tc;
        double s_int = tau < 1.0 ? c->ramp * (tc2 * tc2) * (2.5 - 3.0 * tau + tau * tau)
                                 : t - 0.5 * c->ramp;
        double sig = (tc * tc2) * (10.0 - 15.0 * tc + 6.0 * tc2);
        double dsig = 30.0 * tc2 * ((1.0 - tc) * (1.0 - tc));
        phi = rate * s_int;
        dphi = rate * sig;
        ddphi = rate * dsig / c->ramp;
    }
    phi = phi + c->start_angle;
    e[0] = cos(phi);
    e[1] = sin(phi);
    n[0] = -sin(phi);
    n[1] = cos(phi);
    for (k = 0; k < 2; ++k) {
        xy[k] = c->center[k] + r * e[k];
        vxy[k] = r * dphi * n[k];
        axy[k] = r * ddphi * n[k] - r * (dphi * dphi) * e[k];
    }
    fb_inverse_acceleration_kinematics(m, xy, vxy, axy, th, w, alpha);
}
