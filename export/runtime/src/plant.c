/* The simulated robot: fivebar_jax/sim/plants/analytic.py (AnalyticPlant), operation for operation:
 * forward dynamics of the plant's parameters under a torque held over the tick, integrated with
 * classical RK4 or semi-implicit Euler (omega first, then theta with the new omega) in
 * `substeps` equal steps per tick. */
#include <string.h>

#include "fivebar/fivebar.h"

void fb_plant_init(fb_plant *p, const fb_model *params, fb_integrator integrator, int substeps,
                   const double theta0[2], const double omega0[2])
{
    memset(p, 0, sizeof *p);
    p->params = *params;
    p->integrator = integrator;
    p->substeps = substeps < 1 ? 1 : substeps;
    p->theta[0] = theta0[0];
    p->theta[1] = theta0[1];
    p->omega[0] = omega0[0];
    p->omega[1] = omega0[1];
}

static void euler_step(const fb_model *m, double th[2], double w[2], const double tau[2],
                       double h)
{
    double acc[2];
    int j;
    fb_forward_dynamics(m, th, w, tau, acc);
    for (j = 0; j < 2; ++j) {
        w[j] = w[j] + h * acc[j];
        th[j] = th[j] + h * w[j];
    }
}

static void rk4_step(const fb_model *m, double th[2], double w[2], const double tau[2], double h)
{
    double k1w[2], k2w[2], k3w[2], k4w[2], k1t[2], k2t[2], k3t[2], k4t[2], x[2], v[2];
    int j;
    fb_forward_dynamics(m, th, w, tau, k1w);
    for (j = 0; j < 2; ++j) {
        k1t[j] = w[j];
        x[j] = th[j] + 0.5 * h * k1t[j];
        v[j] = w[j] + 0.5 * h * k1w[j];
    }
    fb_forward_dynamics(m, x, v, tau, k2w);
    for (j = 0; j < 2; ++j) {
        k2t[j] = w[j] + 0.5 * h * k1w[j];
        x[j] = th[j] + 0.5 * h * k2t[j];
        v[j] = w[j] + 0.5 * h * k2w[j];
    }
    fb_forward_dynamics(m, x, v, tau, k3w);
    for (j = 0; j < 2; ++j) {
        k3t[j] = w[j] + 0.5 * h * k2w[j];
        x[j] = th[j] + h * k3t[j];
        v[j] = w[j] + h * k3w[j];
    }
    fb_forward_dynamics(m, x, v, tau, k4w);
    for (j = 0; j < 2; ++j) {
        k4t[j] = w[j] + h * k3w[j];
        th[j] = th[j] + h / 6.0 * (k1t[j] + 2.0 * k2t[j] + 2.0 * k3t[j] + k4t[j]);
        w[j] = w[j] + h / 6.0 * (k1w[j] + 2.0 * k2w[j] + 2.0 * k3w[j] + k4w[j]);
    }
}

void fb_plant_step(fb_plant *p, const double tau[2], double dt)
{
    double h = dt / p->substeps;
    int i;
    for (i = 0; i < p->substeps; ++i) {
        if (p->integrator == FB_INTEGRATOR_RK4)
            rk4_step(&p->params, p->theta, p->omega, tau, h);
        else
            euler_step(&p->params, p->theta, p->omega, tau, h);
    }
}
