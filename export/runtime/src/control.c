/* The discrete CTC controller: fivebar_jax/control.py, operation for operation, plus the
 * runtime's safety monitors (fb_controller_tick). No allocation, no I/O. */
#include <math.h>
#include <string.h>

#include "fivebar/fivebar.h"
#include "internal.h"

static double clip(double x, double lo, double hi)
{
    /* jnp.clip = minimum(maximum(x, lo), hi), NaN stays NaN */
    if (x != x) return x;
    return x < lo ? lo : (x > hi ? hi : x);
}

static int finite2(const double v[2]) { return isfinite(v[0]) && isfinite(v[1]); }

const char *fb_fault_name(fb_fault f)
{
    return (f >= 0 && f < FB_FAULT_COUNT_) ? FB_FAULT_NAMES[f] : "unknown";
}

void fb_quantize(const fb_model *m, const double theta[2], double theta_m[2])
{
    int j;
    for (j = 0; j < 2; ++j) {
        double q = 2.0 * FB_PI / m->act.encoder_counts[j];
        /* control.quantize: theta + stop_gradient(round(theta / q) * q - theta); jnp.round
         * rounds half to even, as nearbyint does in the default rounding mode. */
        theta_m[j] = theta[j] + (nearbyint(theta[j] / q) * q - theta[j]);
    }
}

void fb__ctc_torque_d(const fb_model *m, const fb_gains *g, const fb__directions_t *d,
                      const double th[2], const double w[2], const double th_ref[2],
                      const double w_ref[2], const double a_ref[2], const double int_e[2],
                      double tau[2])
{
    double alpha_cmd[2];
    int j;
    for (j = 0; j < 2; ++j) {
        double e = th_ref[j] - th[j], e_dot = w_ref[j] - w[j];
        alpha_cmd[j] = a_ref[j] + g->kp[j] * e + g->kv[j] * e_dot + g->ki[j] * int_e[j];
    }
    fb__inverse_dynamics_d(m, d, w, alpha_cmd, tau);
}

void fb_ctc_torque(const fb_model *m, const fb_gains *g, const double th[2], const double w[2],
                   const double th_ref[2], const double w_ref[2], const double a_ref[2],
                   const double int_e[2], double tau[2])
{
    fb__directions_t d;
    fb__directions(m, th, &d);
    fb__ctc_torque_d(m, g, &d, th, w, th_ref, w_ref, a_ref, int_e, tau);
}

void fb_saturate(const fb_model *m, const double tau[2], double tau_sat[2])
{
    int j;
    for (j = 0; j < 2; ++j)
        tau_sat[j] = clip(tau[j], -m->act.torque_limit[j], m->act.torque_limit[j]);
}

void fb_controller_setup(fb_controller *ctl, const fb_gain_file *gf)
{
    memset(ctl, 0, sizeof *ctl);
    ctl->model = gf->model;
    ctl->gains = gf->gains;
    ctl->config = gf->controller;
    ctl->limits = gf->limits;
    ctl->dt = 1.0 / gf->controller.rate_hz;
    /* ControllerConfig.filter_coefficient: math.exp(-2.0 * math.pi * fc * dt) */
    ctl->filter_a = gf->controller.velocity_cutoff_hz > 0.0
                        ? exp(-2.0 * FB_PI * gf->controller.velocity_cutoff_hz * ctl->dt)
                        : 0.0;
    ctl->fault = FB_FAULT_NONE;
    ctl->fault_tick = -1;
}

static void measure(const fb_controller *ctl, const double theta[2], double theta_m[2])
{
    if (ctl->config.quantize) {
        fb_quantize(&ctl->model, theta, theta_m);
    } else {
        theta_m[0] = theta[0];
        theta_m[1] = theta[1];
    }
}

void fb_controller_init(fb_controller *ctl, const double theta_reading[2])
{
    memset(&ctl->state, 0, sizeof ctl->state);
    measure(ctl, theta_reading, ctl->state.theta_prev);
    ctl->fault = FB_FAULT_NONE;
    ctl->fault_tick = -1;
    ctl->tick = 0;
}

/* controller_step from the link directions d of theta_m */
static void step_d(const fb_controller *ctl, fb_controller_state *s, const double theta_m[2],
                   const fb__directions_t *d, const double th_ref[2], const double w_ref[2],
                   const double a_ref[2], fb_tick_output *out)
{
    double dt = ctl->dt, a = ctl->filter_a, lim = ctl->config.integral_limit;
    int j;
    for (j = 0; j < 2; ++j) {
        double omega_raw = (theta_m[j] - s->theta_prev[j]) / dt;
        double e = th_ref[j] - theta_m[j];
        int wound = (s->tau_cmd_prev[j] != s->tau_sat_prev[j]) && (s->tau_cmd_prev[j] * e > 0);
        out->theta_m[j] = theta_m[j];
        out->omega[j] = a == 0.0 ? omega_raw : a * s->omega[j] + (1.0 - a) * omega_raw;
        out->int_e[j] = wound ? s->int_e[j] : clip(s->int_e[j] + e * dt, -lim, lim);
    }
    fb__ctc_torque_d(&ctl->model, &ctl->gains, d, theta_m, out->omega, th_ref, w_ref, a_ref,
                     out->int_e, out->tau_cmd);
    if (ctl->config.saturate) {
        fb_saturate(&ctl->model, out->tau_cmd, out->tau_sat);
    } else {
        out->tau_sat[0] = out->tau_cmd[0];
        out->tau_sat[1] = out->tau_cmd[1];
    }
    for (j = 0; j < 2; ++j) {
        out->tau_applied[j] = ctl->config.delay_ticks == 1 ? s->tau_sat_prev[j] : out->tau_sat[j];
        s->theta_prev[j] = theta_m[j];
        s->omega[j] = out->omega[j];
        s->int_e[j] = out->int_e[j];
        s->tau_cmd_prev[j] = out->tau_cmd[j];
        s->tau_sat_prev[j] = out->tau_sat[j];
    }
}

void fb_controller_step(const fb_controller *ctl, fb_controller_state *s,
                        const double theta_m[2], const double th_ref[2], const double w_ref[2],
                        const double a_ref[2], fb_tick_output *out)
{
    fb__directions_t d;
    fb__directions(&ctl->model, theta_m, &d);
    step_d(ctl, s, theta_m, &d, th_ref, w_ref, a_ref, out);
}

/* The safety monitors before a step; d receives the link directions of theta_m. */
static fb_fault check_before_step(const fb_controller *ctl, const double theta_m[2],
                                  const double th_ref[2], const double w_ref[2],
                                  const double a_ref[2], fb__directions_t *d)
{
    double type1, type2;
    int j;
    if (!finite2(theta_m) || !finite2(th_ref) || !finite2(w_ref) || !finite2(a_ref))
        return FB_FAULT_NONFINITE;
    for (j = 0; j < 2; ++j) {
        double omega_raw = (theta_m[j] - ctl->state.theta_prev[j]) / ctl->dt;
        if (!(fabs(omega_raw) <= ctl->limits.max_velocity[j]))
            return FB_FAULT_OVERSPEED;
    }
    fb__directions(&ctl->model, theta_m, d);
    fb__singularity_d(d, &type1, &type2);
    /* NaN (an unassemblable reading) fails these comparisons too */
    if (!(type1 >= ctl->limits.singularity_margin) || !(type2 >= ctl->limits.singularity_margin))
        return FB_FAULT_SINGULARITY;
    return FB_FAULT_NONE;
}

fb_fault fb_controller_tick(fb_controller *ctl, const double theta_reading[2], int encoder_ok,
                            const double th_ref[2], const double w_ref[2],
                            const double a_ref[2], fb_tick_output *out)
{
    fb_fault fault = ctl->fault;
    double theta_m[2] = {0.0, 0.0};
    fb__directions_t d;

    if (fault == FB_FAULT_NONE) {
        if (!encoder_ok) {
            fault = FB_FAULT_ENCODER_LOST;
        } else {
            measure(ctl, theta_reading, theta_m);
            fault = check_before_step(ctl, theta_m, th_ref, w_ref, a_ref, &d);
        }
    }
    if (fault == FB_FAULT_NONE) {
        fb_controller_state next = ctl->state;
        step_d(ctl, &next, theta_m, &d, th_ref, w_ref, a_ref, out);
        if (!finite2(out->tau_cmd) || !finite2(out->omega) || !finite2(out->int_e))
            fault = FB_FAULT_NONFINITE;
        else
            ctl->state = next;
    }
    if (fault != FB_FAULT_NONE) {
        /* safe state: zero torque, fault latched */
        memset(out, 0, sizeof *out);
        out->theta_m[0] = theta_m[0];
        out->theta_m[1] = theta_m[1];
        if (ctl->fault == FB_FAULT_NONE) {
            ctl->fault = fault;
            ctl->fault_tick = ctl->tick;
        }
    }
    ctl->tick++;
    return ctl->fault;
}
