/* The controller tick: quantisation, velocity estimate, integral clamp and anti-windup,
 * saturation, delay, and the safe state (zero torque, latched) on NaN, a lost encoder, over-speed
 * and a near-singular configuration, and the controlled stop along the reference's path. */
#include <string.h>

#include "check.h"

/* A straight path in joint space at constant rate: theta0 + rate s. */
typedef struct {
    double theta0[2], rate[2];
} line_path;

static int line_at(void *ctx, double s, double th[2], double w[2], double a[2])
{
    const line_path *p = (const line_path *)ctx;
    int j;
    for (j = 0; j < 2; ++j) {
        th[j] = p->theta0[j] + p->rate[j] * s;
        w[j] = p->rate[j];
        a[j] = 0.0;
    }
    return 1;
}

static fb_controller make(const fb_gain_file *gf, double cutoff, int delay)
{
    fb_gain_file g = *gf;
    fb_controller c;
    g.controller.velocity_cutoff_hz = cutoff;
    g.controller.delay_ticks = delay;
    fb_controller_setup(&c, &g);
    return c;
}

int main(int argc, char **argv)
{
    fb_gain_file gf;
    const fb_model *m;
    double th[2], zero[2] = {0, 0};
    fb_tick_output out;
    int i, j;
    if (argc < 2) return 2;
    gf = load_or_die(argv[1]);
    m = &gf.model;
    random_configuration(m, th);

    /* quantisation: the nearest count, idempotent */
    for (i = 0; i < 1000; ++i) {
        double x[2] = {uniform(-4, 4), uniform(-4, 4)}, q1[2], q2[2];
        fb_quantize(m, x, q1);
        fb_quantize(m, q1, q2);
        for (j = 0; j < 2; ++j) {
            double q = 2.0 * FB_PI / m->act.encoder_counts[j];
            double counts = q1[j] / q;
            CHECK(fabs(counts - nearbyint(counts)) < 1e-6, "a whole count: %.9f", counts);
            CHECK(fabs(q1[j] - x[j]) <= 0.5 * q * (1 + 1e-9), "nearest count");
            CHECK_CLOSE(q2[j], q1[j], 4e-16 * fabs(q1[j]), "idempotent");
        }
    }

    /* velocity: raw differences, and the low-pass a w + (1 - a) raw */
    {
        fb_controller c = make(&gf, 0.0, 0);
        double th1[2] = {th[0] + 1e-3, th[1] - 2e-3};
        fb_controller_init(&c, th);
        fb_controller_tick(&c, th1, 1, th1, zero, zero, &out);
        {
            double th0m[2], th1m[2];
            fb_quantize(m, th, th0m);
            fb_quantize(m, th1, th1m);
            for (j = 0; j < 2; ++j)
                CHECK_CLOSE(out.omega[j], (th1m[j] - th0m[j]) / c.dt, 1e-12, "raw velocity");
        }
        c = make(&gf, 50.0, 0);
        fb_controller_init(&c, th);
        fb_controller_tick(&c, th1, 1, th1, zero, zero, &out);
        {
            double a = exp(-2.0 * FB_PI * 50.0 * c.dt), raw0, th0m[2];
            fb_quantize(m, th, th0m);
            raw0 = (out.theta_m[0] - th0m[0]) / c.dt;
            CHECK_CLOSE(out.omega[0], (1.0 - a) * raw0, 1e-12, "filtered velocity from rest");
        }
    }

    /* integral: e dt, clamped; held while the last command saturated in the direction of e */
    {
        fb_controller c = make(&gf, 0.0, 0);
        fb_controller_state s;
        double ref[2] = {th[0] + 0.01, th[1] - 0.01}, thm[2];
        fb_quantize(m, th, thm);
        memset(&s, 0, sizeof s);
        memcpy(s.theta_prev, thm, sizeof thm);
        fb_controller_step(&c, &s, thm, ref, zero, zero, &out);
        CHECK_CLOSE(out.int_e[0], (ref[0] - thm[0]) * c.dt, 1e-18, "integral e dt");
        s.int_e[0] = c.config.integral_limit;
        s.int_e[1] = -c.config.integral_limit;
        s.tau_cmd_prev[0] = s.tau_sat_prev[0] = 0.1;
        s.tau_cmd_prev[1] = s.tau_sat_prev[1] = -0.1;
        fb_controller_step(&c, &s, thm, ref, zero, zero, &out);
        CHECK(out.int_e[0] == c.config.integral_limit && out.int_e[1] == -c.config.integral_limit,
              "clamped at +-integral_limit: %g %g", out.int_e[0], out.int_e[1]);
        /* wound: tau_cmd_prev != tau_sat_prev and tau_cmd_prev e > 0 -> held */
        s.int_e[0] = 0.01;
        s.int_e[1] = 0.01;
        s.tau_cmd_prev[0] = 5.0;   s.tau_sat_prev[0] = 1.7;  /* e0 > 0, same sign: hold */
        s.tau_cmd_prev[1] = 5.0;   s.tau_sat_prev[1] = 1.7;  /* e1 < 0, opposite: integrate */
        fb_controller_step(&c, &s, thm, ref, zero, zero, &out);
        CHECK(out.int_e[0] == 0.01, "anti-windup holds: %g", out.int_e[0]);
        CHECK_CLOSE(out.int_e[1], 0.01 + (ref[1] - thm[1]) * c.dt, 1e-18, "unwinds");
    }

    /* saturation at the torque limit, and the one-tick delay */
    {
        fb_controller c = make(&gf, 0.0, 1);
        fb_controller_state s;
        double ref[2] = {th[0] + 2.0, th[1] - 2.0}, thm[2];
        fb_quantize(m, th, thm);
        memset(&s, 0, sizeof s);
        memcpy(s.theta_prev, thm, sizeof thm);
        s.tau_sat_prev[0] = 0.25;
        s.tau_sat_prev[1] = -0.5;
        fb_controller_step(&c, &s, thm, ref, zero, zero, &out);
        for (j = 0; j < 2; ++j) {
            CHECK(fabs(out.tau_cmd[j]) > m->act.torque_limit[j], "big error saturates: %g", out.tau_cmd[j]);
            CHECK(fabs(out.tau_sat[j]) == m->act.torque_limit[j], "clipped at the limit");
            CHECK(out.tau_sat[j] * out.tau_cmd[j] > 0, "same sign");
        }
        CHECK(out.tau_applied[0] == 0.25 && out.tau_applied[1] == -0.5, "delay: previous tau_sat");
    }

    /* safe state */
    {
        fb_controller c = make(&gf, 0.0, 0);
        double nan_th[2] = {th[0], NAN}, ref[2] = {th[0] + 0.01, th[1]};
        fb_fault f;
        fb_controller_init(&c, th);
        f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        CHECK(f == FB_FAULT_NONE && out.tau_applied[0] != 0, "normal tick");
        f = fb_controller_tick(&c, nan_th, 1, ref, zero, zero, &out);
        CHECK(f == FB_FAULT_NONFINITE, "NaN reading: %s", fb_fault_name(f));
        CHECK(out.tau_applied[0] == 0 && out.tau_applied[1] == 0, "zero torque");
        f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        CHECK(f == FB_FAULT_NONFINITE && out.tau_applied[0] == 0 && c.fault_tick == 1, "latched");
        fb_controller_init(&c, th);
        CHECK(c.fault == FB_FAULT_NONE, "init clears the fault");

        f = fb_controller_tick(&c, th, 0, ref, zero, zero, &out);
        CHECK(f == FB_FAULT_ENCODER_LOST && out.tau_applied[0] == 0, "lost encoder");

        fb_controller_init(&c, th);
        {
            double nan_ref[2] = {NAN, 0};
            f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
            CHECK(f == FB_FAULT_NONE, "a good reference first");
            f = fb_controller_tick(&c, th, 1, nan_ref, zero, zero, &out);
            CHECK(f == FB_FAULT_REFERENCE && fb_controller_stopping(&c)
                      && c.monitor.stop_kind == FB_STOP_JOINTS,
                  "NaN reference: %s, a controlled stop per joint (the path cannot be trusted)",
                  fb_fault_name(f));
        }

        fb_controller_init(&c, th);
        {
            double far[2] = {ref[0] + 0.02, ref[1]}; /* 20 rad/s of reference at 1 kHz */
            f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
            f = fb_controller_tick(&c, th, 1, far, zero, zero, &out);
            CHECK(f == FB_FAULT_REFERENCE, "reference jump: %s", fb_fault_name(f));
        }

        fb_controller_init(&c, th);
        {
            double jump[2] = {th[0] + 0.1, th[1]}; /* 100 rad/s at 1 kHz */
            f = fb_controller_tick(&c, jump, 1, ref, zero, zero, &out);
            CHECK(f == FB_FAULT_OVERSPEED && out.tau_applied[0] == 0, "encoder jump: %s", fb_fault_name(f));
        }

        {
            /* knees almost together: type 2 below the margin */
            double xk = 0.5 * m->lengths[0], yk = sqrt(m->lengths[4] * m->lengths[4] - xk * xk);
            double sing[2];
            sing[0] = atan2(yk, xk - m->lengths[0]);
            sing[1] = atan2(yk, xk) + 0.01;
            fb_controller_init(&c, sing);
            f = fb_controller_tick(&c, sing, 1, sing, zero, zero, &out);
            CHECK(f == FB_FAULT_SINGULARITY && out.tau_applied[0] == 0, "near singularity: %s", fb_fault_name(f));
        }
    }

    /* a late tick: the velocity divides by the measured time since the last read */
    {
        fb_controller c = make(&gf, 0.0, 0);
        double th2[2] = {th[0] + 2e-3, th[1] - 4e-3}, thm0[2], thm2[2];
        fb_controller_init(&c, th);
        fb_controller_tick_dt(&c, 2.0 * c.dt, th2, 1, th2, zero, zero, &out);
        fb_quantize(m, th, thm0);
        fb_quantize(m, th2, thm2);
        for (j = 0; j < 2; ++j)
            CHECK_CLOSE(out.omega[j], (thm2[j] - thm0[j]) / (2.0 * c.dt), 1e-12,
                        "velocity over two periods");
    }

    /* a held reading under full torque: stuck_encoder after stuck_encoder_time, zero torque */
    {
        fb_controller c = make(&gf, 0.0, 0);
        double w_ref[2] = {5.0, 0.0}; /* kv (5 rad/s) saturates; no position error */
        long k, n = (long)ceil(c.limits.stuck_encoder_time / c.dt);
        fb_fault f = FB_FAULT_NONE;
        fb_controller_init(&c, th);
        for (k = 0; k <= n + 1 && f == FB_FAULT_NONE; ++k)
            f = fb_controller_tick(&c, th, 1, th, w_ref, zero, &out);
        CHECK(f == FB_FAULT_STUCK_ENCODER, "stuck encoder: %s", fb_fault_name(f));
        CHECK(c.fault_tick >= n - 1 && c.fault_tick <= n + 1, "after the window: %ld", c.fault_tick);
        CHECK(out.tau_applied[0] == 0 && out.tau_applied[1] == 0 && fb_controller_stopped(&c),
              "zero torque");
    }

    /* tracking error: the controlled stop holds, then zero torque after hold_time */
    {
        fb_controller c = make(&gf, 0.0, 0);
        double ref[2] = {th[0] + 2.0 * c.limits.tracking_error_limit[0], th[1]};
        long k, hold = (long)llround(c.limits.hold_time / c.dt);
        fb_fault f;
        c.limits.stuck_encoder_time = 1.0; /* a reading held still is the point here */
        c.limits.saturation_time_limit = 1.0;
        fb_controller_init(&c, th);
        f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        CHECK(f == FB_FAULT_TRACKING_ERROR && fb_controller_stopping(&c), "tracking: %s",
              fb_fault_name(f));
        for (k = 0; k < hold - 1; ++k) f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        CHECK(fb_controller_stopping(&c) && !fb_controller_stopped(&c), "holding");
        CHECK(fabs(out.tau_applied[0]) > 0, "holds against gravity: %g", out.tau_applied[0]);
        f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        f = fb_controller_tick(&c, th, 1, ref, zero, zero, &out);
        CHECK(fb_controller_stopped(&c) && out.tau_applied[0] == 0 && out.tau_applied[1] == 0,
              "zero torque after the hold");
        CHECK(f == FB_FAULT_TRACKING_ERROR, "still latched: %s", fb_fault_name(f));
        CHECK(strcmp(fb_fault_name(FB_FAULT_STUCK_ENCODER), "stuck_encoder") == 0, "names");
    }
    /* the controlled stop along the path: an operator's stop on a straight joint-space path,
     * the robot on its reference (readings = the reference used, no quantisation) */
    {
        fb_controller c = make(&gf, 0.0, 0);
        line_path path = {{th[0], th[1]}, {1.0, -0.5}};
        double ref[2], w[2], a[2], prev_speed = 1e300, s_end, duration;
        long k, stop_at = 100, n;
        int on_line = 1, slowing = 1;
        c.config.quantize = 0;
        fb_controller_set_path(&c, line_at, &path);
        fb_controller_init(&c, th);
        for (k = 0; k < stop_at; ++k) {
            line_at(&path, (double)k * c.dt, ref, w, a);
            fb_controller_set_reference_time(&c, (double)k * c.dt);
            fb_controller_tick(&c, k ? ref : th, 1, ref, w, a, &out);
        }
        fb_controller_request_stop(&c);
        CHECK(fb_controller_stopping(&c) && c.monitor.stop_kind == FB_STOP_PATH, "path stop");
        duration = 1.5 * fmax(1.0 / c.limits.stop_deceleration[0],
                              0.5 / c.limits.stop_deceleration[1]);
        CHECK_CLOSE(c.monitor.stop_duration, duration, 1e-15, "1.5 max |w| / deceleration");
        s_end = (double)(stop_at - 1) * c.dt + 0.5 * duration;
        n = (long)ceil(duration / c.dt) + 10;
        for (k = 0; k < n; ++k) {
            double speed;
            fb_controller_tick(&c, ref, 1, ref, w, a, &out); /* reading: the last reference */
            fb_controller_stop_reference(&c, ref, w, a);
            speed = fabs(w[0]) + fabs(w[1]);
            slowing &= speed <= prev_speed + 1e-12;
            prev_speed = speed;
            /* on the path: theta - theta0 along the rate (1, -0.5) */
            on_line &= fabs((ref[0] - th[0]) * -0.5 - (ref[1] - th[1]) * 1.0) < 1e-12;
        }
        CHECK(on_line && slowing, "the stop's reference stays on the path and slows down");
        CHECK(w[0] == 0.0 && w[1] == 0.0 && a[0] == 0.0 && a[1] == 0.0, "at rest");
        CHECK_CLOSE(ref[0], th[0] + s_end, 1e-12, "comes to rest half the duration further on");
        CHECK(fb_controller_stopping(&c) && fabs(out.tau_applied[0]) > 0, "then holds");
    }
    return check_report("test_control");
}
