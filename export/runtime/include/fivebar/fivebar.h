/*
 * fivebar: C99 runtime of the five-bar (2-RR) computed-torque controller.
 *
 * The same model as the JAX package fivebar_jax (model/closed_form.py, model/kinematics.py,
 * model/dynamics.py, model/friction.py, control/ctc.py, sim/plants/analytic.py,
 * trajectories.circle): the controller, plant and circle operation for operation, the dynamics
 * by another formulation (src/dynamics.c); the parity tests (tests/test_export_runtime.py) hold
 * the two to 1e-12. Each name of a Python function in these comments resolves in the package
 * (tests/test_export_gainfile.py checks). SI units throughout; per-joint arrays are ordered
 * (joint 2, joint 5) = (theta2, theta5); per-link arrays (link 2, link 3, link 4, link 5).
 *
 * Nothing in this header allocates or does I/O except the gain-file loader
 * (fb_load_gain_file), which runs before the control loop starts.
 */
#ifndef FIVEBAR_FIVEBAR_H
#define FIVEBAR_FIVEBAR_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FB_PI 3.141592653589793

/* The gain-file layout (the structs fb_gain_file, fb_model, fb_actuators, fb_gains, fb_config,
 * fb_limits, fb_provenance, fb_robot_id, fb_plant_file, fb_robot_file), the status codes
 * fb_status, the faults fb_fault, the rating FB_RATED_* and the key tables the loader is driven
 * by: generated from fivebar_jax/spec (python -m fivebar_jax.export.codegen). */
#include "fivebar/generated_schema.h"

typedef struct {
    fb_status code;
    int line;          /* 1-based line of the offending text, 0 if not tied to a line */
    char message[256]; /* one line, no newline */
} fb_error;

const char *fb_status_name(fb_status code);    /* "FB_ERR_UNKNOWN_KEY", ... */
const char *fb_status_summary(fb_status code); /* "unknown key", ... */

/* Parse and validate a gain file held in memory (no allocation; no I/O). */
fb_status fb_parse_gain_file(const char *text, size_t length, fb_gain_file *out, fb_error *err);
/* Read the file at path (at most FB_GAIN_FILE_MAX_BYTES) and parse it. */
fb_status fb_load_gain_file(const char *path, fb_gain_file *out, fb_error *err);
/* The rules of the file's meaning alone (GAIN_RULES of fivebar_jax/spec/layout.py, in their
 * order), e.g. for a gain set compiled in from the header written by `fivebar export --header`. */
fb_status fb_validate_gain_file(const fb_gain_file *gf, fb_error *err);

fb_status fb_parse_plant_file(const char *text, size_t length, fb_plant_file *out, fb_error *err);
fb_status fb_load_plant_file(const char *path, fb_plant_file *out, fb_error *err);
/* The plant file's rules (finite, ranges, geometry) on a model. */
fb_status fb_validate_model(const fb_model *m, fb_error *err);

/* The robot configuration (schema "fivebar-robot/1"): its name and model hash. */
fb_status fb_parse_robot_file(const char *text, size_t length, fb_robot_file *out, fb_error *err);
fb_status fb_load_robot_file(const char *path, fb_robot_file *out, fb_error *err);
/* FB_ERR_WRONG_ROBOT unless the gain file's robot name and model hash are the robot's. */
fb_status fb_check_robot(const fb_gain_file *gf, const fb_robot_file *robot, fb_error *err);
/* robot.model_sha256 of a model: SHA-256 of its [model] then [actuators] values in layout
 * order, doubles as IEEE-754 binary64 little-endian, ints as int32 little-endian
 * (fivebar_jax.spec.layout.model_identity_values). */
void fb_model_sha256(const fb_model *m, char hex[65]);

/* The sampled-data rule for one joint (fivebar_jax.control.stability.joints_stable): every
 * root of the discrete closed loop's characteristic polynomial
 * (stability.characteristic_polynomial; with ki = 0 its z = 1 factor divided out) within
 * |z| <= radius, the roots found by Aberth-Ehrlich iteration. dt [s], filter_a = exp(-2 pi fc dt) or 0, delay_ticks 0 or 1. */
int fb_joint_sampled_data_stable(double kp, double kv, double ki, double dt, double filter_a,
                                 int delay_ticks, double radius);
/* The same with the gain file's [drive] in the loop (stability.joints_stable_with_drive):
 * the command reaches a first-order current loop (time constant current_time_constant [s])
 * latency_fraction (0..1) of a tick late; every root z = 1 + w of
 * stability.drive_characteristic_polynomial (built in w) decays at least at min_decay_rate
 * [1/s]: 2 Re w + |w|^2 <= exp(-2 min_decay_rate dt) - 1. */
int fb_joint_drive_stable(double kp, double kv, double ki, double dt, double filter_a,
                          int delay_ticks, double latency_fraction, double current_time_constant,
                          double min_decay_rate);

/* ---- CSV rows (fivebar-rt eval, step, model, run --reference) ---- */
typedef enum {
    FB_CSV_OK = 0,
    FB_CSV_NOT_A_NUMBER = 1, /* column *column is not a number */
    FB_CSV_NONFINITE = 2,    /* column *column is NaN, inf or overflows */
    FB_CSV_WRONG_COUNT = 3   /* not exactly n comma-separated numbers */
} fb_csv_status;
/* Parse a NUL-terminated line (no newline) of exactly n finite numbers into x. */
fb_csv_status fb_parse_csv_row(const char *line, double *x, int n, int *column);

/* ---- SHA-256 (FIPS 180-4), used for the gain file's checksum ---- */
void fb_sha256(const void *data, size_t length, unsigned char digest[32]);
void fb_sha256_hex(const void *data, size_t length, char hex[65]);

/* ---- Kinematics (fivebar_jax.model.kinematics) ---- */
/* xy (2) [m] -> theta (2); mode NULL: m->working_mode. */
void fb_inverse_kinematics(const fb_model *m, const double xy[2], const int *mode, double th[2]);
void fb_knee_points(const fb_model *m, const double th[2], double c[2], double d[2]);
/* theta (2) -> (theta3, theta4); NaN where the loop cannot close. */
void fb_passive_angles(const fb_model *m, const double th[2], double th34[2]);
void fb_forward_kinematics(const fb_model *m, const double th[2], double xy[2]);
/* Row-major 2x2 matrices: a[2*i + j]. */
void fb_passive_jacobian(const fb_model *m, const double th[2], double jp[4]);
void fb_jacobian(const fb_model *m, const double th[2], double j[4]);
void fb_inverse_jacobian(const fb_model *m, const double th[2], double ji[4]);
void fb_passive_acceleration_bias(const fb_model *m, const double th[2], const double w[2],
                                  double bias[2]);
/* (theta, omega, alpha) of the joints from P, V_P, A_P. */
void fb_inverse_acceleration_kinematics(const fb_model *m, const double xy[2],
                                        const double vxy[2], const double axy[2],
                                        double th[2], double w[2], double alpha[2]);
/* type1 = min(|sin(t3 - t2)|, |sin(t4 - t5)|), type2 = |sin(t3 - t4)|. */
void fb_singularity_measures(const fb_model *m, const double th[2], double *type1,
                             double *type2);

/* ---- Dynamics (fivebar_jax.model.dynamics, closed form; friction.friction_torque) ---- */
void fb_dynamics_terms(const fb_model *m, const double th[2], const double w[2],
                       double mass_matrix[4], double cw[2], double g[2]);
void fb_friction_torque(const fb_actuators *a, const double w[2], double tau[2]);
void fb_inverse_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double alpha[2], double tau[2]);
void fb_forward_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double tau[2], double alpha[2]);

/* ---- Controller (fivebar_jax.control.ctc) ---- */
typedef struct {
    double theta_prev[2];
    double omega[2];
    double int_e[2];
    double tau_cmd_prev[2];
    double tau_sat_prev[2];
} fb_controller_state;

typedef struct {
    double theta_m[2];     /* encoder reading used by the tick [rad] */
    double omega[2];       /* velocity estimate [rad/s] */
    double int_e[2];       /* integral state [rad s] */
    double tau_cmd[2];     /* CTC torque before saturation [N m] */
    double tau_sat[2];     /* after saturation */
    double tau_applied[2]; /* what goes to the amplifiers this tick (0 in the safe state) */
} fb_tick_output;

const char *fb_fault_name(fb_fault f);

/* The controlled stop decelerates to rest, then holds (limits.stop_mode = FB_STOP_HOLD: CTC at
 * rest, the model's gravity compensated, for limits.hold_time) or zeroes the torque:
 *   FB_STOP_PATH   along the reference's path (fb_controller_set_path): its path time s is
 *                  time-scaled from the speed 1 at the fault to 0 by a smoothstep
 *                  sdot = 1 - 3u^2 + 2u^3, u = tau / T, T = 1.5 max_j |omega_ref_j| /
 *                  stop_deceleration_j (so the peak |omega_ref s''| is at most
 *                  stop_deceleration); it comes to rest T / 2 of path time further on.
 *   FB_STOP_JOINTS each joint from its measured angle and velocity at stop_deceleration (no
 *                  path given, a reference fault, or the path not defined that far or not
 *                  usable: non-finite, too fast, a jump). */
typedef enum { FB_STOP_NONE = 0, FB_STOP_PATH = 1, FB_STOP_JOINTS = 2 } fb_stop_kind;

typedef struct {
    long saturated_ticks[2];      /* consecutive ticks the joint's torque was saturated */
    double saturation_theta[2];   /* encoder reading when that run of saturation began */
    int stopping;                 /* 1 while the controlled stop runs */
    int stopped;                  /* 1 once the stop has ended (zero torque from then on) */
    long stop_tick;               /* tick the stop began, -1: none */
    long stop_origin;             /* the tick its reference's time tau counts from */
    fb_stop_kind stop_kind;
    double stop_theta[2], stop_omega[2]; /* FB_STOP_JOINTS: the measured state at its start */
    double stop_s0, stop_duration; /* FB_STOP_PATH: path time at the fault, T [s] */
    double stop_rest;             /* tau [s] from which it is at rest */
    int have_ref;                 /* the reference the last tick used (tick ref_tick): */
    long ref_tick;
    double ref_th[2], ref_w[2], ref_a[2], ref_time;
} fb_monitor_state;

/* The reference's path at path time s [s] (the reference's own time): theta, its derivatives
 * d/ds and d^2/ds^2. Returns 0 where it is not defined (past its end). */
typedef int (*fb_path_fn)(void *ctx, double s, double th[2], double w[2], double a[2]);

typedef struct {
    fb_model model;
    fb_gains gains;
    fb_config config;
    fb_limits limits;
    double dt;          /* 1 / rate_hz */
    double filter_a;    /* exp(-2 pi fc dt), 0 without filter */
    fb_controller_state state;
    fb_monitor_state monitor;
    fb_fault fault;     /* latched until fb_controller_init */
    long fault_tick;
    long tick;
    fb_path_fn path;    /* NULL: the controlled stop is FB_STOP_JOINTS */
    void *path_ctx;
    double reference_time; /* path time of the reference the next tick gets */
} fb_controller;

/* Encoder quantisation of theta as in ctc.quantize: theta + (round(theta/q) q - theta). */
void fb_quantize(const fb_model *m, const double theta[2], double theta_m[2]);
/* tau = inverse_dynamics(model, th, w, alpha_ref + Kp e + Kv e_dot + Ki int_e). */
void fb_ctc_torque(const fb_model *m, const fb_gains *g, const double th[2], const double w[2],
                   const double th_ref[2], const double w_ref[2], const double a_ref[2],
                   const double int_e[2], double tau[2]);
void fb_saturate(const fb_model *m, const double tau[2], double tau_sat[2]);

/* Copy the gain file's settings into ctl (no state reset). */
void fb_controller_setup(fb_controller *ctl, const fb_gain_file *gf);
/* Power-on state (ctc.init_controller): encoder read at theta_reading, zero velocity
 * estimate, integral and torques; clears a latched fault. */
void fb_controller_init(fb_controller *ctl, const double theta_reading[2]);
/* controller_step of control/ctc.py from an encoder reading theta_m (already quantised) with the
 * nominal dt: pure, no safety checks. */
void fb_controller_step(const fb_controller *ctl, fb_controller_state *state,
                        const double theta_m[2], const double th_ref[2], const double w_ref[2],
                        const double a_ref[2], fb_tick_output *out);
/* One control tick of the runtime: measure (quantise), the monitors, controller_step; dt_read
 * [s] is the measured time since the previous encoder read (the velocity estimate and the
 * integral use it, so a late tick does not inflate the velocity). encoder_ok = 0 reports a lost
 * encoder. A fault latches (until fb_controller_init): a "zero" fault of FB_FAULT_CONTROLLED_STOP
 * zeroes the torque at once; a "controlled" one starts the controlled stop of limits.stop_mode
 * (fb_controller_stopped() tells when it is over). Returns the latched fault. */
fb_fault fb_controller_tick_dt(fb_controller *ctl, double dt_read, const double theta_reading[2],
                               int encoder_ok, const double th_ref[2], const double w_ref[2],
                               const double a_ref[2], fb_tick_output *out);
/* fb_controller_tick_dt with the nominal dt. */
fb_fault fb_controller_tick(fb_controller *ctl, const double theta_reading[2], int encoder_ok,
                            const double th_ref[2], const double w_ref[2],
                            const double a_ref[2], fb_tick_output *out);
/* Latch a fault found outside the tick (overrun watchdog, failed torque write). */
void fb_controller_fault(fb_controller *ctl, fb_fault fault);
/* Begin the controlled stop without a fault (an operator's stop, SIGINT). */
void fb_controller_request_stop(fb_controller *ctl);
/* 1 when the torque is zero for good: a zero-stop fault, or the controlled stop over. */
int fb_controller_stopped(const fb_controller *ctl);
/* 1 while the controlled stop runs. */
int fb_controller_stopping(const fb_controller *ctl);
/* The controlled stop follows the reference's path (set after fb_controller_setup). */
void fb_controller_set_path(fb_controller *ctl, fb_path_fn path, void *ctx);
/* The path time [s] of the reference the next tick is given (the loop's t). */
void fb_controller_set_reference_time(fb_controller *ctl, double t);
/* Upper bound [s] on a controlled stop: deceleration (with a fall-back from the path to the
 * joints) and hold. */
double fb_controller_longest_stop(const fb_controller *ctl);
/* The reference the last tick of the controlled stop followed. */
void fb_controller_stop_reference(const fb_controller *ctl, double th[2], double w[2],
                                  double a[2]);

/* ---- Simulated plant (fivebar_jax.sim.plants.analytic.AnalyticPlant) ---- */
typedef enum { FB_INTEGRATOR_RK4 = 0, FB_INTEGRATOR_EULER = 1 } fb_integrator;
typedef struct {
    fb_model params;
    fb_integrator integrator;
    int substeps;
    double theta[2];
    double omega[2];
} fb_plant;

void fb_plant_init(fb_plant *p, const fb_model *params, fb_integrator integrator, int substeps,
                   const double theta0[2], const double omega0[2]);
/* One control tick of length dt under constant torque tau. */
void fb_plant_step(fb_plant *p, const double tau[2], double dt);

/* ---- Reference: the paper's circle (fivebar_jax.control.trajectories.circle) ---- */
typedef struct {
    double center[2];   /* [m] */
    double diameter;    /* [m] */
    double period;      /* [s] per revolution */
    double ramp;        /* [s] quintic ramp of the angular rate from rest; 0: none */
    double start_angle; /* [rad] */
} fb_circle;

void fb_circle_paper(fb_circle *c); /* centre (0.0775, 0.35), diameter 0.1, 4 s, ramp 1 s */
void fb_circle_reference(const fb_model *m, const fb_circle *c, double t, double th[2],
                         double w[2], double alpha[2]);

#ifdef __cplusplus
}
#endif
#endif /* FIVEBAR_FIVEBAR_H */
