/* The 1 kHz control loop of fivebar-rt (see fivebar/rt.h). */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>

#include "fivebar/rt.h"

#define STACK_PREFAULT_BYTES (256 * 1024)
#define NS_PER_S 1000000000LL

#if defined(__SANITIZE_ADDRESS__)
#define FB_UNDER_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define FB_UNDER_ASAN 1
#endif
#endif

static volatile sig_atomic_t stop_requested = 0;

void fb_loop_request_stop(void) { stop_requested = 1; }

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

static void sleep_until(int64_t deadline)
{
    struct timespec ts;
    ts.tv_sec = (time_t)(deadline / NS_PER_S);
    ts.tv_nsec = (long)(deadline % NS_PER_S);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
        if (stop_requested) return;
    }
}

/* Touch the stack the loop will use, so that no page fault happens inside it. */
static void prefault_stack(void)
{
    volatile unsigned char buf[STACK_PREFAULT_BYTES];
    size_t i;
    for (i = 0; i < sizeof buf; i += 4096) buf[i] = 0;
}

static void warn(fb_loop_stats *s, const char *text)
{
    size_t used = strlen(s->warnings);
    snprintf(s->warnings + used, sizeof s->warnings - used, "%s%s", used ? "; " : "", text);
    fprintf(stderr, "fivebar-rt: warning: %s\n", text);
}

static void realtime_setup(const fb_loop_config *cfg, fb_loop_stats *s)
{
    struct sched_param sp;
    char msg[200];
#ifdef FB_UNDER_ASAN
    warn(s, "built with AddressSanitizer: mlockall skipped (its shadow memory cannot be locked)");
#else
    if (mlockall(MCL_CURRENT | MCL_FUTURE) == 0) {
        s->mlocked = 1;
    } else {
        snprintf(msg, sizeof msg, "mlockall failed (%s): pages may fault during the loop",
                 strerror(errno));
        warn(s, msg);
    }
#endif
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = cfg->priority;
    if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0) {
        s->sched_fifo = 1;
    } else {
        snprintf(msg, sizeof msg,
                 "cannot set SCHED_FIFO priority %d (%s): normal scheduling, expect jitter",
                 cfg->priority, strerror(errno));
        warn(s, msg);
    }
}

static void record_hist(uint32_t *hist, int bins, int64_t value, int64_t bin_width)
{
    int64_t b = value < 0 ? 0 : value / bin_width;
    if (b >= bins - 1) b = bins - 1;
    hist[b]++;
}

static double hist_percentile(const uint32_t *hist, int bins, int64_t bin_width, double q,
                              int64_t max_value)
{
    double total = 0, acc = 0;
    int b;
    for (b = 0; b < bins; ++b) total += hist[b];
    if (total == 0) return 0.0;
    for (b = 0; b < bins; ++b) {
        acc += hist[b];
        if (acc >= q * total) {
            if (b == bins - 1) return (double)max_value;
            return ((double)b + 0.5) * (double)bin_width; /* bin centre */
        }
    }
    return (double)max_value;
}

double fb_stats_latency_percentile(const fb_loop_stats *s, double q)
{
    return hist_percentile(s->latency_hist, FB_LATENCY_BINS, 1000, q, s->latency_max);
}

double fb_stats_tick_percentile(const fb_loop_stats *s, double q)
{
    return hist_percentile(s->tick_hist, FB_TICK_BINS, 10, q, s->tick_max);
}

void fb_loop_run(const fb_loop_config *cfg, fb_controller *ctl, fb_hw *hw,
                 fb_reference_fn reference, void *reference_ctx, fb_loop_stats *s)
{
    const double dt = ctl->dt;
    const int64_t period = (int64_t)llround(1e9 * dt);
    const long capacity = cfg->log_capacity > cfg->ticks ? cfg->log_capacity : cfg->ticks;
    int64_t deadline, prev_wake = 0;
    long k, late_run = 0;
    double zero[2] = {0.0, 0.0}, last_read = 0.0;
    double th_ref[2] = {0.0, 0.0}, w_ref[2] = {0.0, 0.0}, a_ref[2] = {0.0, 0.0};
    int overran = 0;

    s->ticks_requested = cfg->ticks;
    s->latency_min = INT64_MAX;
    s->tick_min = INT64_MAX;
    s->fault = FB_FAULT_NONE;
    s->fault_tick = -1;
    s->stop_tick = -1;
    s->stopped_tick = -1;
    if (!cfg->fast && cfg->realtime) realtime_setup(cfg, s);
    prefault_stack();

    deadline = now_ns();
    /* k: the tick on the reference's time base; row: ticks run (rows of the log). The loop
     * runs the requested ticks, and past them only to finish a controlled stop. */
    for (k = 0; s->ticks_run < capacity; ++k) {
        const long row = s->ticks_run;
        double theta[2], read_at;
        double t = (double)k / ctl->config.rate_hz; /* as trajectories.ticks */
        fb_tick_output out;
        fb_hw_status st;
        fb_fault fault;
        int64_t t0, t1;
        int j, stopping = fb_controller_stopping(ctl);

        if (k >= cfg->ticks && !stopping) break;
        if (stop_requested && !s->interrupted) {
            s->interrupted = 1;
            fb_controller_request_stop(ctl);
            stopping = fb_controller_stopping(ctl);
        }
        if (!cfg->fast) {
            int64_t wake, lat;
            sleep_until(deadline);
            wake = now_ns();
            lat = wake - deadline;
            if (lat < s->latency_min) s->latency_min = lat;
            if (lat > s->latency_max) s->latency_max = lat;
            s->latency_sum += (double)lat;
            record_hist(s->latency_hist, FB_LATENCY_BINS, lat, 1000);
            if (k > 0) {
                int64_t jit = (wake - prev_wake) - period;
                int64_t a = jit < 0 ? -jit : jit;
                if (a > s->jitter_max_abs) s->jitter_max_abs = a;
                s->jitter_sum_sq += (double)jit * (double)jit;
                s->jitter_count++;
            }
            prev_wake = wake;
        }

        t0 = now_ns();
        st = hw->read_encoders(hw->ctx, theta);
        read_at = hw->read_time ? hw->read_time(hw->ctx) : (double)now_ns() * 1e-9;
        {
            /* the overrun watchdog: a read more than 1.5 periods after the last one on the
             * world's clock, or on hardware a tick that ended past its deadline, is late;
             * overrun_limit late ticks in a row fault (the simulated world waits for a late
             * tick: only its own clock counts) */
            double dt_read = row == 0 ? dt : read_at - last_read;
            int late;
            /* a read on time is one period: not the clock's rounding of it (1 ns) */
            if (fabs(dt_read - dt) < 1e-9) dt_read = dt;
            late = (row > 0 && dt_read > 1.5 * dt) || (overran && !hw->advance);
            s->late_ticks += late;
            late_run = late ? late_run + 1 : 0;
            if (late_run >= ctl->limits.overrun_limit) fb_controller_fault(ctl, FB_FAULT_OVERRUN);
            last_read = read_at;
            if (!stopping && !reference(reference_ctx, k, t, th_ref, w_ref, a_ref)) break;
            /* (while stopping the controller follows its own stop reference) */
            fb_controller_set_reference_time(ctl, t);
            fault = fb_controller_tick_dt(ctl, dt_read, theta, st == FB_HW_OK, th_ref, w_ref,
                                          a_ref, &out);
        }
        if (hw->write_torques(hw->ctx, out.tau_applied) != FB_HW_OK) {
            fb_controller_fault(ctl, FB_FAULT_TORQUE_WRITE);
            if (ctl->fault == FB_FAULT_TORQUE_WRITE) ctl->fault_tick = ctl->tick - 1; /* this tick's */
            fault = ctl->fault;
            memset(out.tau_applied, 0, sizeof out.tau_applied);
            hw->write_torques(hw->ctx, zero); /* try to leave the drives at zero */
        }
        t1 = now_ns();

        if (t1 - t0 < s->tick_min) s->tick_min = t1 - t0;
        if (t1 - t0 > s->tick_max) s->tick_max = t1 - t0;
        s->tick_sum += (double)(t1 - t0);
        record_hist(s->tick_hist, FB_TICK_BINS, t1 - t0, 10);
        s->ticks_run = row + 1;

        if (fb_controller_stopping(ctl)) /* log the reference the stop followed */
            fb_controller_stop_reference(ctl, th_ref, w_ref, a_ref);
        if (cfg->log) {
            double *r = cfg->log + (size_t)row * FB_LOG_COLUMNS;
            r[0] = t;
            r[1] = out.theta_m[0];
            r[2] = out.theta_m[1];
            r[3] = out.tau_applied[0];
            r[4] = out.tau_applied[1];
            r[5] = out.omega[0];
            r[6] = out.omega[1];
            r[7] = th_ref[0];
            r[8] = th_ref[1];
            r[9] = w_ref[0];
            r[10] = w_ref[1];
            r[11] = a_ref[0];
            r[12] = a_ref[1];
        }
        if (fault != FB_FAULT_NONE && s->fault == FB_FAULT_NONE) {
            s->fault = fault;
            s->fault_tick = ctl->fault_tick;
        }
        if (ctl->monitor.stop_tick >= 0) s->stop_tick = ctl->monitor.stop_tick;
        s->stop_kind = ctl->monitor.stop_kind;
        if (fb_controller_stopped(ctl)) {
            s->stopped_tick = row;
            break;
        }
        if (!stopping && fault == FB_FAULT_NONE) {
            for (j = 0; j < 2; ++j) {
                double e = fabs(th_ref[j] - out.theta_m[j]);
                if (e > s->max_error[j]) s->max_error[j] = e;
                s->sse[j] += e * e;
                if (out.tau_cmd[j] != out.tau_sat[j]) s->saturated_ticks[j]++;
            }
        }
        for (j = 0; j < 2; ++j)
            if (fabs(out.tau_applied[j]) > s->max_tau[j]) s->max_tau[j] = fabs(out.tau_applied[j]);
        if (hw->advance) hw->advance(hw->ctx, dt);

        deadline += period;
        overran = 0;
        if (!cfg->fast) {
            int64_t now = now_ns();
            if (now > deadline) {
                s->overruns++;
                overran = 1;
                while (deadline < now) {
                    deadline += period;
                    s->missed_deadlines++;
                    /* on hardware the world moved on: keep the reference on wall-clock time
                     * (the log then shows the gap); the simulated robot waits instead */
                    if (!hw->advance) k++;
                }
            }
        }
    }
    hw->write_torques(hw->ctx, zero);
    if (s->latency_min == INT64_MAX) s->latency_min = 0;
    if (s->tick_min == INT64_MAX) s->tick_min = 0;
}
