/*
 * fivebar/rt.h: the 1 kHz loop of fivebar-rt and its hardware interface (POSIX).
 *
 * The loop: SCHED_FIFO priority 49 when permitted (else a warning and normal scheduling),
 * mlockall, a pre-faulted stack, clock_nanosleep on absolute CLOCK_MONOTONIC deadlines,
 * overrun counting and latency/jitter histograms. Per tick: read encoders, reference,
 * fb_controller_tick (quantise, safety, CTC, saturation), write torques. Everything the loop
 * touches is allocated and pre-faulted before it starts; it does no I/O besides the hardware
 * calls (the log is a preallocated table written out after the loop).
 */
#ifndef FIVEBAR_RT_H
#define FIVEBAR_RT_H

#include <stdint.h>

#include "fivebar/fivebar.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef enum {
    FB_HW_OK = 0,
    FB_HW_ENCODER_LOST = 1, /* no valid reading this tick (cable, counter card, CAN timeout) */
    FB_HW_UNAVAILABLE = 2,  /* the back end cannot be opened (e.g. the EPOS2 stub) */
    FB_HW_ERROR = 3
} fb_hw_status;

/* The hardware interface: read encoders, write torques. */
typedef struct {
    const char *name;
    void *ctx;
    /* Both joint angles [rad at the joint]. */
    fb_hw_status (*read_encoders)(void *ctx, double theta[2]);
    /* Both joint torques [N m at the joint], held until the next write; anything but FB_HW_OK
     * latches the torque_write fault. */
    fb_hw_status (*write_torques)(void *ctx, const double tau[2]);
    /* Time [s] of the last encoder read on the world's clock; NULL on hardware, where the loop
     * reads CLOCK_MONOTONIC right after read_encoders. The velocity estimate divides by the
     * difference of two reads. */
    double (*read_time)(void *ctx);
    /* Simulated robot only: let the world move by dt under the held torque; NULL on hardware,
     * where time passes by itself. Called after the tick, outside its timing. */
    void (*advance)(void *ctx, double dt);
    /* Zero torque, disable the drives, release the device. */
    void (*close)(void *ctx);
} fb_hw;

/* ---- back end 1: the simulated robot (fb_plant integrated in C) ---- */
/* Faults the simulated robot can be told to have (tests of the monitors); -1: never. Ticks
 * count the loop's encoder reads from 0. */
typedef struct {
    long lose_encoder_at;     /* the read reports a lost encoder */
    long block_at;            /* from this tick the robot is blocked: it no longer moves */
    long freeze_encoder_at;   /* from this tick the encoder repeats its last reading */
    long miss_deadlines_at;   /* from this tick, miss_deadlines ticks come one period late */
    long miss_deadlines;      /*   (the world moves on for two periods under the held torque) */
    long fail_torque_write_at; /* this write (and every later one) fails */
} fb_sim_faults;

typedef struct {
    fb_plant plant;
    double tau[2];
    long reads;
    long periods;         /* control periods the world has moved */
    double time;          /* [s] the world's clock: periods / rate_hz */
    double read_at;       /* [s] time of the last read */
    double frozen[2];     /* the frozen encoder's reading */
    fb_sim_faults faults;
    double *truth;        /* optional (capacity x 5): t, theta2, theta5, omega2, omega5 per read */
    long truth_capacity;
    long truth_rows;
    double rate_hz;
} fb_sim_backend;

void fb_hw_sim_open(fb_hw *hw, fb_sim_backend *sim, const fb_model *plant_params,
                    fb_integrator integrator, int substeps, const double theta0[2],
                    const double omega0[2], double rate_hz);

/* ---- back end 2: the EPOS2 24/2 amplifiers + encoder card of the paper's PC-104 (stub) ---- */
fb_hw_status fb_hw_epos2_open(fb_hw *hw, const char *device, char *message, unsigned long cap);

/* ---- the loop ---- */
#define FB_LOG_COLUMNS 13 /* t, theta2, theta5, tau2, tau5, omega2, omega5, 6 references */
#define FB_LATENCY_BINS 2001 /* 1 us bins, 0 .. 2000 us; the last one counts the rest */
#define FB_TICK_BINS 10001   /* 10 ns bins, 0 .. 100 us; the last one counts the rest */

/* Reference of tick k (time t): theta, omega, alpha (2 each). Returns 0 when exhausted. */
typedef int (*fb_reference_fn)(void *ctx, long k, double t, double th[2], double w[2],
                               double alpha[2]);

typedef struct {
    long ticks;
    long log_capacity; /* rows of log: ticks plus the longest controlled stop */
    int fast;     /* run without sleeping (tests): no deadlines, no real-time setup */
    int realtime; /* try SCHED_FIFO + mlockall (ignored when fast) */
    int priority; /* SCHED_FIFO priority, 49 as on the paper's PC-104 */
    double *log;  /* NULL, or ticks x FB_LOG_COLUMNS, row-major, preallocated */
} fb_loop_config;

typedef struct {
    long ticks_requested;
    long ticks_run;
    long overruns;         /* ticks that ended after the next deadline */
    long missed_deadlines; /* deadlines skipped to catch up */
    int sched_fifo;        /* 1 if SCHED_FIFO was set */
    int mlocked;           /* 1 if mlockall succeeded */
    char warnings[512];
    /* wake-up latency: actual wake-up minus deadline [ns] */
    int64_t latency_min, latency_max;
    double latency_sum;
    uint32_t latency_hist[FB_LATENCY_BINS];
    /* period jitter: (wake_k - wake_{k-1}) - period [ns] */
    int64_t jitter_max_abs;
    double jitter_sum_sq;
    long jitter_count;
    /* compute time of one tick (read, reference, controller, write) [ns] */
    int64_t tick_min, tick_max;
    double tick_sum;
    uint32_t tick_hist[FB_TICK_BINS];
    /* control outcome */
    fb_fault fault;
    long fault_tick;
    long stop_tick;      /* tick the controlled stop began, -1: none */
    int stop_kind;       /* fb_stop_kind: none, along the path, or per joint (at the end) */
    long stopped_tick;   /* tick from which the torque was zero for good, -1: never */
    int interrupted;     /* 1 when fb_loop_request_stop (SIGINT, SIGTERM) ended the run */
    long late_ticks;     /* reads that came more than 1.5 periods after the previous one */
    double max_error[2]; /* |theta_ref - theta_m| */
    double sse[2];
    long saturated_ticks[2];
    double max_tau[2]; /* |tau_applied| */
} fb_loop_stats;

/* Request a stop from a signal handler: the controlled stop of limits.stop_mode, then the loop
 * ends (torque zero). */
void fb_loop_request_stop(void);

/* Run the loop; stats must be zeroed storage (it is large: keep it static or on the heap). */
void fb_loop_run(const fb_loop_config *cfg, fb_controller *ctl, fb_hw *hw,
                 fb_reference_fn reference, void *reference_ctx, fb_loop_stats *stats);

/* Percentiles (q in [0, 1]) from the histograms [ns]. */
double fb_stats_latency_percentile(const fb_loop_stats *s, double q);
double fb_stats_tick_percentile(const fb_loop_stats *s, double q);

#ifdef __cplusplus
}
#endif
#endif /* FIVEBAR_RT_H */
