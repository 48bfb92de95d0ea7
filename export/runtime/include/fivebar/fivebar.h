/*
 * fivebar: C99 runtime of the five-bar (2-RR) computed-torque controller.
 *
 * The same math as the JAX package fivebar_jax (model/closed_form.py, model/kinematics.py, model/dynamics.py,
 * model/friction.py, control.py, sim/plants/analytic.py, trajectories.circle), operation for operation,
 * so that the parity tests can hold the two to 1e-12. SI units throughout; per-joint arrays are ordered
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

/* ---- Actuator rating of the hardware this runtime drives (Maxon RE30 + GP32 66:1). ----
 * The loader refuses a gain file whose limits exceed these. Joint torque: 1.7 N m continuous
 * (DESIGN.md; about 2 A of the EPOS2 24/2 through Kt 25.9 mN m/A, 66:1, 50 %). Joint
 * velocity: the GP32's 6000 rpm maximum input speed through 66:1. Override at build time
 * with -DFB_RATED_TORQUE_NM=... / -DFB_RATED_VELOCITY_RAD_S=... for other hardware. */
#ifndef FB_RATED_TORQUE_NM
#define FB_RATED_TORQUE_NM 1.7
#endif
#ifndef FB_RATED_VELOCITY_RAD_S
#define FB_RATED_VELOCITY_RAD_S (6000.0 * 2.0 * FB_PI / 60.0 / 66.0)
#endif
/* A limit counts as beyond the rating when it exceeds it by more than this fraction (1 ppm:
 * a float32 round trip of 1.7 is not a request for more torque). */
#define FB_RATING_TOLERANCE 1e-6

/* ---- Parameters (mirror FiveBarParams / ActuatorParams of fivebar_jax.params) ---- */
typedef struct {
    double gear_ratio[2];         /* [-] */
    double efficiency[2];         /* [-] in (0, 1] */
    double torque_constant[2];    /* [N m/A at the motor] */
    double torque_limit[2];       /* [N m at the joint]: the controller saturates here */
    double encoder_counts[2];     /* [counts per joint revolution] */
    double armature[2];           /* [kg m^2 reflected to the joint] */
    double viscous[2];            /* [N m s/rad] */
    double coulomb[2];            /* [N m] */
    double stribeck_static[2];    /* [N m] */
    double stribeck_velocity[2];  /* [rad/s] */
    double coulomb_smoothing[2];  /* [rad/s] */
} fb_actuators;

typedef struct {
    double lengths[5];      /* L1..L5 [m] */
    double mass[4];         /* [kg] */
    double inertia[4];      /* Izz about the centre of mass [kg m^2] */
    double com_distance[4]; /* [m] from the proximal joint */
    double com_angle[4];    /* [rad] */
    double payload_mass;    /* [kg] point mass at P */
    double gravity[2];      /* [m/s^2] */
    fb_actuators act;
    int working_mode[2];    /* IK branch signs (leg 2, leg 5), paper (-1, +1) */
    int assembly_mode;      /* FK branch sign, paper +1 */
} fb_model;

typedef struct {
    double kp[2]; /* [1/s^2] */
    double kv[2]; /* [1/s] */
    double ki[2]; /* [1/s^3] */
} fb_gains;

/* Mirror of fivebar_jax.control.ControllerConfig; velocity_cutoff_hz = 0 means no filter. */
typedef struct {
    double rate_hz;
    int quantize;
    double velocity_cutoff_hz;
    int delay_ticks;
    double integral_limit; /* [rad s] */
    int saturate;
} fb_config;

/* Safety monitors of the runtime (not part of the JAX controller). */
typedef struct {
    double max_velocity[2];    /* [rad/s]: faster raw encoder velocity -> fault */
    double singularity_margin; /* |sin| measure below which a configuration -> fault */
} fb_limits;

#define FB_STR_MAX 80
typedef struct {
    char source_params_sha256[FB_STR_MAX];
    char source_gains_sha256[FB_STR_MAX];
    char created[FB_STR_MAX];
    char package_version[FB_STR_MAX];
    char generator[FB_STR_MAX];
} fb_provenance;

/* Everything one gain file (schema "fivebar-gains/1") holds. */
typedef struct {
    fb_provenance provenance;
    fb_config controller;
    fb_gains gains;
    fb_limits limits;
    fb_model model;
} fb_gain_file;

/* A plant file (schema "fivebar-plant/1"): the simulated robot's parameters. */
typedef struct {
    fb_provenance provenance;
    fb_model model;
} fb_plant_file;

/* ---- Loader errors: one code per refusal ---- */
typedef enum {
    FB_OK = 0,
    FB_ERR_IO = 1,               /* cannot open or read the file */
    FB_ERR_TOO_LARGE = 2,        /* file larger than FB_GAIN_FILE_MAX_BYTES */
    FB_ERR_ENCODING = 3,         /* a byte that is not printable ASCII, tab or newline */
    FB_ERR_SYNTAX = 4,           /* a line that is not [section], key = value, or a comment */
    FB_ERR_SCHEMA = 5,           /* missing schema, wrong schema, or schema not the first key */
    FB_ERR_UNKNOWN_SECTION = 6,
    FB_ERR_UNKNOWN_KEY = 7,
    FB_ERR_DUPLICATE_KEY = 8,    /* a key or section given twice */
    FB_ERR_MISSING_KEY = 9,
    FB_ERR_TYPE = 10,            /* wrong value type, array length or string length */
    FB_ERR_CHECKSUM = 11,        /* checksum absent from the end, malformed, or not matching */
    FB_ERR_NONFINITE = 12,       /* NaN or inf (also a number that overflows) */
    FB_ERR_NONPOSITIVE_GAIN = 13,/* kp <= 0, kv <= 0 or ki < 0 */
    FB_ERR_UNSTABLE_GAINS = 14,  /* outside the Routh-Hurwitz region kv kp > ki */
    FB_ERR_LIMIT_EXCEEDS_ACTUATOR = 15, /* torque or velocity limit above the rating */
    FB_ERR_INVALID_VALUE = 16,   /* any other value out of its range */
    FB_ERR_COUNT_ = 17
} fb_status;

typedef struct {
    fb_status code;
    int line;          /* 1-based line of the offending text, 0 if not tied to a line */
    char message[256]; /* one line, no newline */
} fb_error;

#define FB_GAIN_FILE_MAX_BYTES 65536

const char *fb_status_name(fb_status code);    /* "FB_ERR_UNKNOWN_KEY", ... */
const char *fb_status_summary(fb_status code); /* "unknown key", ... */

/* Parse and validate a gain file held in memory (no allocation; no I/O). */
fb_status fb_parse_gain_file(const char *text, size_t length, fb_gain_file *out, fb_error *err);
/* Read the file at path (at most FB_GAIN_FILE_MAX_BYTES) and parse it. */
fb_status fb_load_gain_file(const char *path, fb_gain_file *out, fb_error *err);
/* The semantic checks alone (finite, gains, stability, limits, ranges), e.g. for a gain set
 * compiled in from the header written by `fivebar export --header`. */
fb_status fb_validate_gain_file(const fb_gain_file *gf, fb_error *err);

fb_status fb_parse_plant_file(const char *text, size_t length, fb_plant_file *out, fb_error *err);
fb_status fb_load_plant_file(const char *path, fb_plant_file *out, fb_error *err);
fb_status fb_validate_model(const fb_model *m, fb_error *err);

/* ---- SHA-256 (FIPS 180-4), used for the gain file's checksum ---- */
void fb_sha256(const void *data, size_t length, unsigned char digest[32]);
void fb_sha256_hex(const void *data, size_t length, char hex[65]);

/* ---- Kinematics (fivebar_jax.kinematics) ---- */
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

/* ---- Dynamics (fivebar_jax.dynamics, closed form; actuators.friction_torque) ---- */
void fb_dynamics_terms(const fb_model *m, const double th[2], const double w[2],
                       double mass_matrix[4], double cw[2], double g[2]);
void fb_friction_torque(const fb_actuators *a, const double w[2], double tau[2]);
void fb_inverse_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double alpha[2], double tau[2]);
void fb_forward_dynamics(const fb_model *m, const double th[2], const double w[2],
                         const double tau[2], double alpha[2]);

/* ---- Controller (fivebar_jax.control) ---- */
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

typedef enum {
    FB_FAULT_NONE = 0,
    FB_FAULT_NONFINITE = 1,     /* NaN/inf in a reading, a reference or a torque */
    FB_FAULT_ENCODER_LOST = 2,  /* the hardware reported no valid encoder reading */
    FB_FAULT_OVERSPEED = 3,     /* raw encoder velocity beyond limits.max_velocity */
    FB_FAULT_SINGULARITY = 4    /* unassemblable or within singularity_margin */
} fb_fault;

const char *fb_fault_name(fb_fault f);

typedef struct {
    fb_model model;
    fb_gains gains;
    fb_config config;
    fb_limits limits;
    double dt;          /* 1 / rate_hz */
    double filter_a;    /* exp(-2 pi fc dt), 0 without filter */
    fb_controller_state state;
    fb_fault fault;     /* latched until fb_controller_init */
    long fault_tick;
    long tick;
} fb_controller;

/* Encoder quantisation of theta as in control.quantize: theta + (round(theta/q) q - theta). */
void fb_quantize(const fb_model *m, const double theta[2], double theta_m[2]);
/* tau = inverse_dynamics(model, th, w, alpha_ref + Kp e + Kv e_dot + Ki int_e). */
void fb_ctc_torque(const fb_model *m, const fb_gains *g, const double th[2], const double w[2],
                   const double th_ref[2], const double w_ref[2], const double a_ref[2],
                   const double int_e[2], double tau[2]);
void fb_saturate(const fb_model *m, const double tau[2], double tau_sat[2]);

/* Copy the gain file's settings into ctl (no state reset). */
void fb_controller_setup(fb_controller *ctl, const fb_gain_file *gf);
/* Power-on state (control.init_controller): encoder read at theta_reading, zero velocity
 * estimate, integral and torques; clears a latched fault. */
void fb_controller_init(fb_controller *ctl, const double theta_reading[2]);
/* controller_step of control.py from an encoder reading theta_m (already quantised):
 * pure, no safety checks. */
void fb_controller_step(const fb_controller *ctl, fb_controller_state *state,
                        const double theta_m[2], const double th_ref[2], const double w_ref[2],
                        const double a_ref[2], fb_tick_output *out);
/* One control tick of the runtime: measure (quantise), safety checks, controller_step.
 * encoder_ok = 0 reports a lost encoder. On a fault (or one latched before) the output torque
 * is zero and stays zero until fb_controller_init. Returns the (latched) fault. */
fb_fault fb_controller_tick(fb_controller *ctl, const double theta_reading[2], int encoder_ok,
                            const double th_ref[2], const double w_ref[2],
                            const double a_ref[2], fb_tick_output *out);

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

/* ---- Reference: the paper's circle (fivebar_jax.trajectories.circle) ---- */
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
