/* The discrete CTC controller: fivebar_jax/control/ctc.py, operation for operation, plus the
 * runtime's monitors and controlled stop (fb_controller_tick_dt; the faults and limits are
 * fivebar_jax/spec's FAULTS and RUNTIME_LIMITS). No allocation, no I/O. */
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
        /* ctc.quantize: theta + stop_gradient(round(theta / q) * q - theta); jnp.round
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

static void monitor_reset(fb_monitor_state *m)
{
    memset(m, 0, sizeof *m);
    m->stop_tick = -1;
}

void fb_controller_init(fb_controller *ctl, const double theta_reading[2])
{
    memset(&ctl->state, 0, sizeof ctl->state);
    measure(ctl, theta_reading, ctl->state.theta_prev);
    monitor_reset(&ctl->monitor);
    ctl->fault = FB_FAULT_NONE;
    ctl->fault_tick = -1;
    ctl->tick = 0;
}

/* controller_step from the link directions d of theta_m, over dt since the last reading */
static void step_d(const fb_controller *ctl, fb_controller_state *s, double dt,
                   const double theta_m[2], const fb__directions_t *d, const double th_ref[2],
                   const double w_ref[2], const double a_ref[2], fb_tick_output *out)
{
    double a = ctl->filter_a, lim = ctl->config.integral_limit;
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
    step_d(ctl, s, ctl->dt, theta_m, &d, th_ref, w_ref, a_ref, out);
}

/* Whether a reference is usable after the one the last tick used, dt [s] later: finite,
 * within max_velocity, no step larger than max_velocity allows (the pre-run check of
 * fivebar-rt run, mid-run). */
static int reference_usable(const fb_controller *ctl, double dt, const double th[2],
                            const double w[2], const double a[2])
{
    const fb_monitor_state *m = &ctl->monitor;
    const double tol = 1.0 + 1e-6; /* the rounding of a reference that is on the limit */
    int j;
    if (!finite2(th) || !finite2(w) || !finite2(a)) return 0;
    for (j = 0; j < 2; ++j) {
        if (!(fabs(w[j]) <= ctl->limits.max_velocity[j] * tol)) return 0;
        if (m->have_ref && !(fabs(th[j] - m->ref_th[j])
                             <= ctl->limits.max_velocity[j] * (dt > ctl->dt ? dt : ctl->dt) * tol))
            return 0;
    }
    return 1;
}

/* The monitors before a step, the readings' first (a zero stop), then the reference's; d
 * receives the link directions of theta_m. */
static fb_fault check_before_step(const fb_controller *ctl, double dt, const double theta_m[2],
                                  const double th_ref[2], const double w_ref[2],
                                  const double a_ref[2], fb__directions_t *d)
{
    double type1, type2;
    int j;
    if (!finite2(theta_m)) return FB_FAULT_NONFINITE;
    for (j = 0; j < 2; ++j) {
        double omega_raw = (theta_m[j] - ctl->state.theta_prev[j]) / dt;
        if (!(fabs(omega_raw) <= ctl->limits.max_velocity[j]))
            return FB_FAULT_OVERSPEED;
    }
    fb__directions(&ctl->model, theta_m, d);
    fb__singularity_d(d, &type1, &type2);
    /* NaN (an unassemblable reading) fails these comparisons too */
    if (!(type1 >= ctl->limits.singularity_margin) || !(type2 >= ctl->limits.singularity_margin))
        return FB_FAULT_SINGULARITY;
    /* (the stop's own reference is checked where it is made) */
    if (!ctl->monitor.stopping && !reference_usable(ctl, dt, th_ref, w_ref, a_ref))
        return FB_FAULT_REFERENCE;
    return FB_FAULT_NONE;
}

/* The monitors on the step's outcome: stuck encoder, saturation time, tracking error. */
static fb_fault check_after_step(fb_controller *ctl, const double th_ref[2],
                                 const fb_tick_output *out)
{
    const fb_limits *lim = &ctl->limits;
    fb_monitor_state *m = &ctl->monitor;
    int j;
    for (j = 0; j < 2; ++j) {
        if (out->tau_cmd[j] != out->tau_sat[j]) {
            if (m->saturated_ticks[j] == 0) m->saturation_theta[j] = out->theta_m[j];
            m->saturated_ticks[j]++;
        } else {
            m->saturated_ticks[j] = 0;
        }
    }
    for (j = 0; j < 2; ++j) {
        double saturated_s = (double)m->saturated_ticks[j] * ctl->dt;
        double count = 2.0 * FB_PI / ctl->model.act.encoder_counts[j];
        /* full torque for the window and the encoder saw (almost) no motion: the robot is
         * blocked or the encoder no longer follows it */
        if (saturated_s >= lim->stuck_encoder_time
            && fabs(out->theta_m[j] - m->saturation_theta[j])
                   < (double)lim->stuck_encoder_counts * count)
            return FB_FAULT_STUCK_ENCODER;
    }
    for (j = 0; j < 2; ++j)
        if ((double)m->saturated_ticks[j] * ctl->dt > lim->saturation_time_limit)
            return FB_FAULT_SATURATION_TIME;
    for (j = 0; j < 2; ++j)
        if (!(fabs(th_ref[j] - out->theta_m[j]) <= lim->tracking_error_limit[j]))
            return FB_FAULT_TRACKING_ERROR;
    return FB_FAULT_NONE;
}

static void latch(fb_controller *ctl, fb_fault fault)
{
    if (ctl->fault != FB_FAULT_NONE || fault == FB_FAULT_NONE) return;
    ctl->fault = fault;
    ctl->fault_tick = ctl->tick;
}

static double max_rest_time(const fb_controller *ctl, const double w[2], double scale)
{
    double t = 0.0;
    int j;
    for (j = 0; j < 2; ++j) {
        double tj = scale * fabs(w[j]) / ctl->limits.stop_deceleration[j];
        if (tj > t) t = tj;
    }
    return t;
}

/* FB_STOP_JOINTS from the measured state now. */
static void begin_joint_stop(fb_controller *ctl)
{
    fb_monitor_state *m = &ctl->monitor;
    m->stop_kind = FB_STOP_JOINTS;
    m->stop_origin = ctl->tick;
    m->stop_theta[0] = ctl->state.theta_prev[0];
    m->stop_theta[1] = ctl->state.theta_prev[1];
    m->stop_omega[0] = ctl->state.omega[0];
    m->stop_omega[1] = ctl->state.omega[1];
    m->stop_rest = max_rest_time(ctl, m->stop_omega, 1.0);
    /* the integral of the tracking error that led here would push on: start from 0 */
    ctl->state.int_e[0] = ctl->state.int_e[1] = 0.0;
}

/* The path time, speed and its rate tau [s] into FB_STOP_PATH (the smoothstep of fivebar.h). */
static void path_time(const fb_monitor_state *m, double tau, double *s, double *sdot,
                      double *sddot)
{
    double T = m->stop_duration, u = T > 0.0 ? tau / T : 1.0;
    if (u > 1.0) u = 1.0;
    if (u < 0.0) u = 0.0;
    *s = m->stop_s0 + T * (u - u * u * u + 0.5 * u * u * u * u);
    *sdot = 1.0 - 3.0 * u * u + 2.0 * u * u * u;
    *sddot = T > 0.0 && u < 1.0 ? 6.0 * u * (u - 1.0) / T : 0.0;
}

/* FB_STOP_PATH's reference tau [s] after the fault; 0 where the path is not defined. */
static int path_reference(const fb_controller *ctl, double tau, double th[2], double w[2],
                          double a[2])
{
    double s, sdot, sddot, dth[2], ddth[2];
    int j;
    path_time(&ctl->monitor, tau, &s, &sdot, &sddot);
    if (!ctl->path(ctl->path_ctx, s, th, dth, ddth)) return 0;
    for (j = 0; j < 2; ++j) {
        w[j] = dth[j] * sdot;
        a[j] = ddth[j] * sdot * sdot + dth[j] * sddot;
    }
    return 1;
}

static void begin_stop(fb_controller *ctl, fb_fault fault)
{
    fb_monitor_state *m = &ctl->monitor;
    if (m->stopping || m->stopped) return;
    m->stopping = 1;
    m->stop_tick = ctl->tick;
    if (ctl->path && fault != FB_FAULT_REFERENCE && m->have_ref) {
        double th[2], w[2], a[2];
        m->stop_kind = FB_STOP_PATH;
        /* tau = 0 at the last reference the robot was given: the stop's first reference is
         * one tick further along the path, whether the fault came during a tick or before */
        m->stop_origin = m->ref_tick;
        m->stop_s0 = m->ref_time;
        m->stop_duration = max_rest_time(ctl, m->ref_w, 1.5);
        m->stop_rest = m->stop_duration;
        /* the path must be defined up to where the stop comes to rest */
        if (path_reference(ctl, m->stop_duration, th, w, a) && finite2(th) && finite2(a))
            return;
    }
    begin_joint_stop(ctl);
}

void fb_controller_fault(fb_controller *ctl, fb_fault fault)
{
    latch(ctl, fault);
    if (fault == FB_FAULT_NONE) return;
    if (FB_FAULT_CONTROLLED_STOP[fault] && !ctl->monitor.stopped)
        begin_stop(ctl, fault);
    else
        ctl->monitor.stopping = 0, ctl->monitor.stopped = 1;
}

void fb_controller_request_stop(fb_controller *ctl) { begin_stop(ctl, FB_FAULT_NONE); }

int fb_controller_stopped(const fb_controller *ctl) { return ctl->monitor.stopped; }

int fb_controller_stopping(const fb_controller *ctl) { return ctl->monitor.stopping; }

void fb_controller_set_path(fb_controller *ctl, fb_path_fn path, void *ctx)
{
    ctl->path = path;
    ctl->path_ctx = ctx;
}

void fb_controller_set_reference_time(fb_controller *ctl, double t) { ctl->reference_time = t; }

double fb_controller_longest_stop(const fb_controller *ctl)
{
    /* a path stop (1.5 r) that falls back to the joints (r), r the slowest joint from
     * max_velocity, then the hold */
    double r = max_rest_time(ctl, ctl->limits.max_velocity, 1.0);
    return 2.5 * r + (ctl->limits.stop_mode == FB_STOP_HOLD ? ctl->limits.hold_time : 0.0);
}

/* FB_STOP_JOINTS' reference tau seconds after it began: per joint, constant deceleration
 * from the measured velocity to rest, then rest. */
static void joint_stop_reference(const fb_controller *ctl, double tau, double th[2],
                                 double w[2], double a[2])
{
    const fb_monitor_state *m = &ctl->monitor;
    int j;
    for (j = 0; j < 2; ++j) {
        double w0 = m->stop_omega[j], dec = ctl->limits.stop_deceleration[j];
        double sgn = w0 > 0 ? 1.0 : (w0 < 0 ? -1.0 : 0.0);
        double t_rest = fabs(w0) / dec;
        double t = tau < t_rest ? tau : t_rest;
        th[j] = m->stop_theta[j] + w0 * t - 0.5 * sgn * dec * t * t;
        w[j] = tau < t_rest ? w0 - sgn * dec * tau : 0.0;
        a[j] = tau < t_rest ? -sgn * dec : 0.0;
    }
}

/* The stop's reference of this tick; a path reference that is not usable (not defined, not
 * finite, too fast, a jump) turns the stop into FB_STOP_JOINTS from the measured state. */
static void stop_reference(fb_controller *ctl, double dt, double th[2], double w[2], double a[2])
{
    fb_monitor_state *m = &ctl->monitor;
    double tau = (double)(ctl->tick - m->stop_origin) * ctl->dt;
    if (m->stop_kind == FB_STOP_PATH) {
        if (path_reference(ctl, tau, th, w, a) && reference_usable(ctl, dt, th, w, a)) return;
        begin_joint_stop(ctl);
        tau = 0.0;
    }
    joint_stop_reference(ctl, tau, th, w, a);
}

void fb_controller_stop_reference(const fb_controller *ctl, double th[2], double w[2],
                                  double a[2])
{
    const fb_monitor_state *m = &ctl->monitor;
    int j;
    for (j = 0; j < 2; ++j) {
        th[j] = m->ref_th[j];
        w[j] = m->ref_w[j];
        a[j] = m->ref_a[j];
    }
}

fb_fault fb_controller_tick_dt(fb_controller *ctl, double dt_read, const double theta_reading[2],
                               int encoder_ok, const double th_ref_in[2],
                               const double w_ref_in[2], const double a_ref_in[2],
                               fb_tick_output *out)
{
    fb_monitor_state *m = &ctl->monitor;
    double theta_m[2] = {0.0, 0.0}, stop_th[2], stop_w[2], stop_a[2];
    const double *th_ref = th_ref_in, *w_ref = w_ref_in, *a_ref = a_ref_in;
    double dt = dt_read > 0.0 && isfinite(dt_read) ? dt_read : ctl->dt;
    fb_fault found = FB_FAULT_NONE;
    fb__directions_t d;

    /* at rest: hold for hold_time (stop_mode hold), or zero torque */
    if (m->stopping
        && (double)(ctl->tick - m->stop_origin) * ctl->dt
               >= m->stop_rest + (ctl->limits.stop_mode == FB_STOP_HOLD ? ctl->limits.hold_time
                                                                        : 0.0)) {
        m->stopping = 0;
        m->stopped = 1;
    }
    if (m->stopping) {
        stop_reference(ctl, dt, stop_th, stop_w, stop_a);
        th_ref = stop_th, w_ref = stop_w, a_ref = stop_a;
    }
    if (!m->stopped) {
        if (!encoder_ok) {
            found = FB_FAULT_ENCODER_LOST;
        } else {
            measure(ctl, theta_reading, theta_m);
            found = check_before_step(ctl, dt, theta_m, th_ref, w_ref, a_ref, &d);
        }
    }
    if (!m->stopped && found == FB_FAULT_NONE) {
        fb_controller_state next = ctl->state;
        step_d(ctl, &next, dt, theta_m, &d, th_ref, w_ref, a_ref, out);
        if (!finite2(out->tau_cmd) || !finite2(out->omega) || !finite2(out->int_e)) {
            found = FB_FAULT_NONFINITE;
        } else {
            int j;
            ctl->state = next;
            /* the reference this tick used: the next one is checked against it, and a stop
             * starts from it */
            for (j = 0; j < 2; ++j) {
                m->ref_th[j] = th_ref[j];
                m->ref_w[j] = w_ref[j];
                m->ref_a[j] = a_ref[j];
            }
            m->ref_time = ctl->reference_time;
            m->ref_tick = ctl->tick;
            m->have_ref = 1;
            found = check_after_step(ctl, th_ref, out);
            /* while stopping only what makes the hold unsafe ends it: a robot that does not
             * move under full torque, or saturation beyond the limit */
            if (m->stopping && found == FB_FAULT_TRACKING_ERROR) found = FB_FAULT_NONE;
            if (m->stopping && found != FB_FAULT_NONE) {
                m->stopping = 0;
                m->stopped = 1;
                latch(ctl, found);
                found = FB_FAULT_NONE;
            }
        }
    }
    if (found != FB_FAULT_NONE) fb_controller_fault(ctl, found);
    if (m->stopped || (found != FB_FAULT_NONE && !m->stopping)) {
        /* zero torque from here on */
        memset(out, 0, sizeof *out);
        out->theta_m[0] = theta_m[0];
        out->theta_m[1] = theta_m[1];
    }
    ctl->tick++;
    return ctl->fault;
}

fb_fault fb_controller_tick(fb_controller *ctl, const double theta_reading[2], int encoder_ok,
                            const double th_ref[2], const double w_ref[2],
                            const double a_ref[2], fb_tick_output *out)
{
    return fb_controller_tick_dt(ctl, ctl->dt, theta_reading, encoder_ok, th_ref, w_ref, a_ref,
                                 out);
}
