/* fivebar-rt: the controller runtime of the five-bar robot.
 *
 *   fivebar-rt run --gains F [--backend sim|epos2] [--duration S] [--log out.csv] ...
 *   fivebar-rt eval --gains F   < states.csv > torques.csv
 *   fivebar-rt step --gains F   < ticks.csv  > outputs.csv
 *   fivebar-rt model --gains F  < motions.csv > terms.csv
 *   fivebar-rt reference --gains F [--duration S] [circle options] > reference.csv
 *   fivebar-rt check (--gains F [--robot R] | --plant F | --robot R)
 *   fivebar-rt stability < gains.csv > stable.csv
 *
 * Run `fivebar-rt help` for the options. Exit status: 0 ok, 1 the loop entered its safe state,
 * 2 bad usage or input (a refused gain file prints its FB_ERR_ code), 3 hardware unavailable;
 * `check` exits with the loader's fb_status code. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "fivebar/fivebar.h"
#include "fivebar/rt.h"

#define EXIT_FAULT 1
#define EXIT_USAGE 2
#define EXIT_HW 3
#define EXIT_INTERRUPTED 130

static const char *USAGE =
    "usage: fivebar-rt COMMAND --gains FILE [options]\n"
    "commands:\n"
    "  run        the control loop (default 1 kHz on the simulated robot)\n"
    "  eval       CSV on stdin (" "theta2,theta5,omega2,omega5,theta2_ref,theta5_ref,omega2_ref,"
    "omega5_ref,alpha2_ref,alpha5_ref,int_e2,int_e5)\n"
    "             -> CSV on stdout (tau2,tau5,tau2_sat,tau5_sat): the CTC torque before and after\n"
    "             saturation\n"
    "  step       one controller tick per row (state + raw angles + references) -> new state\n"
    "  model      kinematics and dynamics terms per row (parity checks)\n"
    "  reference  the circle reference the run command tracks, as CSV\n"
    "  check      validate a gain file (--gains [--robot ROBOT.toml]), a plant file (--plant)\n"
    "             or a robot configuration (--robot); exit status = the fb_status code\n"
    "  stability  CSV kp,kv,ki,rate_hz,velocity_cutoff_hz,delay_ticks,latency,\n"
    "             current_time_constant on stdin -> stable (0/1)\n"
    "             per row: the gain file's sampled-data rule\n"
    "run options:\n"
    "  --backend sim|epos2     simulated robot (default) or the EPOS2 stub\n"
    "  --device DEV            EPOS2 port\n"
    "  --duration S            seconds to run (default 10, or all rows of --reference FILE)\n"
    "  --reference circle|FILE the paper's circle (default) or a CSV with the header\n"
    "                          t,theta2_ref,theta5_ref,omega2_ref,omega5_ref,alpha2_ref,\n"
    "                          alpha5_ref (one row per tick)\n"
    "  --circle-center X,Y --circle-diameter D --circle-period P --circle-ramp R\n"
    "  --circle-start A        circle shape (default: (0.0775, 0.35) m, 0.1 m, 4 s, 1 s, -pi/2)\n"
    "  --robot FILE            the robot configuration (fivebar-robot/1) the gain file must\n"
    "                          match (name and model hash); required with --backend epos2\n"
    "  --plant FILE            plant file (schema fivebar-plant/1) of the simulated robot\n"
    "                          (default: the gain file's model)\n"
    "  --integrator rk4|euler  --substeps N   plant integration (default rk4, 1)\n"
    "  --theta0 A,B --omega0 A,B   initial plant state (default: on the reference, at rest)\n"
    "  --log FILE              the run in the identification CSV format\n"
    "  --truth FILE            simulated robot only: its true t,theta2,theta5,omega2,omega5\n"
    "  --stats FILE            loop statistics as JSON (default: the log's sidecar NAME.json)\n"
    "  --fast                  no sleeping, no real-time setup (tests)\n"
    "  --no-rt                 skip SCHED_FIFO and mlockall\n"
    "  --priority N            SCHED_FIFO priority (default 49)\n"
    "fault injection (simulated robot only; tests of the monitors):\n"
    "  --lose-encoder-at K     report a lost encoder at tick K\n"
    "  --block-at K            the robot is blocked from tick K on\n"
    "  --freeze-encoder-at K   the encoder repeats its reading from tick K on\n"
    "  --reference-jump-at K:A theta2_ref jumps by A rad at tick K (after the reference check)\n"
    "  --payload KG            the simulated robot carries KG at P (the model does not)\n"
    "  --miss-deadlines-at K:N N ticks from tick K come one period late\n"
    "  --fail-torque-write-at K  the torque write fails from tick K on\n"
    "exit status: 0 ok, 1 a fault latched (named on stderr), 2 bad usage or input, 3 hardware\n"
    "unavailable, 130 interrupted (SIGINT/SIGTERM) after the controlled stop\n";

typedef struct {
    const char *command;
    const char *gains, *plant, *robot, *backend, *device, *reference, *log, *truth, *stats;
    const char *integrator;
    double duration;
    int have_duration;
    fb_circle circle;
    int substeps, fast, realtime, priority;
    double theta0[2], omega0[2];
    int have_theta0, have_omega0;
    fb_sim_faults faults;      /* --lose-encoder-at, --block-at, ... (simulated robot only) */
    long reference_jump_at;    /* --reference-jump-at K:A: A rad on theta2_ref from tick K */
    double reference_jump;
    double payload;            /* --payload KG: the simulated robot's payload; < 0: the model's */
    int injecting;             /* any of these given */
} options;

static int usage_error(const char *fmt, ...)
{
    va_list ap;
    fprintf(stderr, "fivebar-rt: error: ");
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fprintf(stderr, "\n");
    return EXIT_USAGE;
}

static int parse_double(const char *s, double *out)
{
    char *end;
    errno = 0;
    *out = strtod(s, &end);
    return end != s && *end == '\0' && errno == 0 && isfinite(*out);
}

/* A whole decimal integer in [lo, hi] ("5abc", "", "1e3" are not). */
static int parse_long(const char *s, long lo, long hi, long *out)
{
    char *end;
    errno = 0;
    *out = strtol(s, &end, 10);
    return end != s && *end == '\0' && errno == 0 && *out >= lo && *out <= hi;
}

/* "K:X": a tick and a number */
static int parse_tick_value(const char *s, long *tick, double *value)
{
    char buf[128], *colon;
    if (strlen(s) >= sizeof buf) return 0;
    strcpy(buf, s);
    colon = strchr(buf, ':');
    if (!colon) return 0;
    *colon = '\0';
    return parse_long(buf, 0, 1000000000L, tick) && parse_double(colon + 1, value);
}

static int parse_pair(const char *s, double out[2])
{
    char buf[128], *comma;
    if (strlen(s) >= sizeof buf) return 0;
    strcpy(buf, s);
    comma = strchr(buf, ',');
    if (!comma) return 0;
    *comma = '\0';
    return parse_double(buf, &out[0]) && parse_double(comma + 1, &out[1]);
}

static int parse_options(int argc, char **argv, options *o)
{
    int i;
    memset(o, 0, sizeof *o);
    o->backend = "sim";
    o->reference = "circle";
    o->integrator = "rk4";
    o->substeps = 1;
    o->realtime = 1;
    o->priority = 49;
    o->duration = 10.0;
    o->faults.lose_encoder_at = o->faults.block_at = o->faults.freeze_encoder_at = -1;
    o->faults.miss_deadlines_at = o->faults.fail_torque_write_at = -1;
    o->reference_jump_at = -1;
    o->payload = -1.0;
    fb_circle_paper(&o->circle);
    if (argc < 2) return usage_error("no command (try: fivebar-rt help)");
    o->command = argv[1];
    for (i = 2; i < argc; ++i) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
#define NEED_VALUE                                                                            \
    do {                                                                                      \
        if (!v) return usage_error("%s needs a value", a);                                   \
        ++i;                                                                                  \
    } while (0)
        if (strcmp(a, "--fast") == 0) {
            o->fast = 1;
        } else if (strcmp(a, "--no-rt") == 0) {
            o->realtime = 0;
        } else if (strcmp(a, "--gains") == 0) {
            NEED_VALUE; o->gains = v;
        } else if (strcmp(a, "--plant") == 0) {
            NEED_VALUE; o->plant = v;
        } else if (strcmp(a, "--robot") == 0) {
            NEED_VALUE; o->robot = v;
        } else if (strcmp(a, "--backend") == 0) {
            NEED_VALUE; o->backend = v;
        } else if (strcmp(a, "--device") == 0) {
            NEED_VALUE; o->device = v;
        } else if (strcmp(a, "--reference") == 0) {
            NEED_VALUE; o->reference = v;
        } else if (strcmp(a, "--log") == 0) {
            NEED_VALUE; o->log = v;
        } else if (strcmp(a, "--truth") == 0) {
            NEED_VALUE; o->truth = v;
        } else if (strcmp(a, "--stats") == 0) {
            NEED_VALUE; o->stats = v;
        } else if (strcmp(a, "--integrator") == 0) {
            NEED_VALUE; o->integrator = v;
            if (strcmp(v, "rk4") != 0 && strcmp(v, "euler") != 0)
                return usage_error("--integrator must be rk4 or euler, got '%s'", v);
        } else if (strcmp(a, "--duration") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->duration) || o->duration <= 0)
                return usage_error("--duration must be a positive number, got '%s'", v);
            o->have_duration = 1;
        } else if (strcmp(a, "--substeps") == 0) {
            long n;
            NEED_VALUE;
            if (!parse_long(v, 1, 1000, &n))
                return usage_error("--substeps must be an integer in 1..1000, got '%s'", v);
            o->substeps = (int)n;
        } else if (strcmp(a, "--priority") == 0) {
            long n;
            NEED_VALUE;
            if (!parse_long(v, 1, 99, &n))
                return usage_error("--priority must be an integer in 1..99, got '%s'", v);
            o->priority = (int)n;
        } else if (strcmp(a, "--lose-encoder-at") == 0 || strcmp(a, "--block-at") == 0
                   || strcmp(a, "--freeze-encoder-at") == 0
                   || strcmp(a, "--fail-torque-write-at") == 0) {
            long *at = strcmp(a, "--lose-encoder-at") == 0   ? &o->faults.lose_encoder_at
                       : strcmp(a, "--block-at") == 0        ? &o->faults.block_at
                       : strcmp(a, "--freeze-encoder-at") == 0 ? &o->faults.freeze_encoder_at
                                                               : &o->faults.fail_torque_write_at;
            NEED_VALUE;
            if (!parse_long(v, 0, 1000000000L, at))
                return usage_error("%s needs a tick (integer >= 0), got '%s'", a, v);
            o->injecting = 1;
        } else if (strcmp(a, "--miss-deadlines-at") == 0) {
            double n;
            NEED_VALUE;
            if (!parse_tick_value(v, &o->faults.miss_deadlines_at, &n) || n < 1 || n != floor(n))
                return usage_error("--miss-deadlines-at needs K:N (tick, count >= 1), got '%s'", v);
            o->faults.miss_deadlines = (long)n;
            o->injecting = 1;
        } else if (strcmp(a, "--reference-jump-at") == 0) {
            NEED_VALUE;
            if (!parse_tick_value(v, &o->reference_jump_at, &o->reference_jump))
                return usage_error("--reference-jump-at needs K:A (tick, rad), got '%s'", v);
            o->injecting = 1;
        } else if (strcmp(a, "--payload") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->payload) || o->payload < 0)
                return usage_error("--payload must be a mass >= 0 [kg], got '%s'", v);
            o->injecting = 1;
        } else if (strcmp(a, "--theta0") == 0) {
            NEED_VALUE;
            if (!parse_pair(v, o->theta0)) return usage_error("--theta0 needs A,B, got '%s'", v);
            o->have_theta0 = 1;
        } else if (strcmp(a, "--omega0") == 0) {
            NEED_VALUE;
            if (!parse_pair(v, o->omega0)) return usage_error("--omega0 needs A,B, got '%s'", v);
            o->have_omega0 = 1;
        } else if (strcmp(a, "--circle-center") == 0) {
            NEED_VALUE;
            if (!parse_pair(v, o->circle.center))
                return usage_error("--circle-center needs X,Y, got '%s'", v);
        } else if (strcmp(a, "--circle-diameter") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->circle.diameter) || o->circle.diameter <= 0)
                return usage_error("--circle-diameter must be > 0, got '%s'", v);
        } else if (strcmp(a, "--circle-period") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->circle.period) || o->circle.period <= 0)
                return usage_error("--circle-period must be > 0, got '%s'", v);
        } else if (strcmp(a, "--circle-ramp") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->circle.ramp) || o->circle.ramp < 0)
                return usage_error("--circle-ramp must be >= 0, got '%s'", v);
        } else if (strcmp(a, "--circle-start") == 0) {
            NEED_VALUE;
            if (!parse_double(v, &o->circle.start_angle))
                return usage_error("--circle-start must be a number, got '%s'", v);
        } else {
            return usage_error("unknown option '%s' (try: fivebar-rt help)", a);
        }
#undef NEED_VALUE
    }
    return 0;
}

/* The gain file, held to the robot configuration when one is given. */
static fb_status load_checked(const options *o, fb_gain_file *gf, fb_error *err)
{
    fb_status st = fb_load_gain_file(o->gains, gf, err);
    if (st == FB_OK && o->robot) {
        fb_robot_file rf;
        st = fb_load_robot_file(o->robot, &rf, err);
        if (st != FB_OK) {
            char inner[160];
            snprintf(inner, sizeof inner, "%.150s", err->message);
            snprintf(err->message, sizeof err->message, "robot file %.60s: %s", o->robot, inner);
            return st;
        }
        st = fb_check_robot(gf, &rf, err);
    }
    return st;
}

static int load_gains(const options *o, fb_gain_file *gf)
{
    fb_error err;
    if (!o->gains) return usage_error("--gains FILE is required");
    if (load_checked(o, gf, &err) != FB_OK)
        return usage_error("%s: %s [%s]", o->gains, err.message, fb_status_name(err.code));
    return 0;
}

/* ---- CSV ---------------------------------------------------------------------------------- */

/* Read the header line and check it; returns 0 on success. */
static int read_header(FILE *in, const char *expected, char **line, size_t *cap, long *lineno)
{
    ssize_t n;
    while ((n = getline(line, cap, in)) >= 0) {
        (*lineno)++;
        while (n > 0 && ((*line)[n - 1] == '\n' || (*line)[n - 1] == '\r')) (*line)[--n] = '\0';
        if (n == 0 || (*line)[0] == '#') continue;
        if (strcmp(*line, expected) != 0)
            return usage_error("stdin line %ld: header must be '%s'", *lineno, expected);
        return 0;
    }
    return usage_error("stdin: no header line (expected '%s')", expected);
}

/* Next data row of exactly n numbers; 1 = row, 0 = end of input, -1 = error (reported). */
static int read_row(FILE *in, double *x, int n, char **line, size_t *cap, long *lineno)
{
    ssize_t len;
    while ((len = getline(line, cap, in)) >= 0) {
        int column;
        (*lineno)++;
        while (len > 0 && ((*line)[len - 1] == '\n' || (*line)[len - 1] == '\r'))
            (*line)[--len] = '\0';
        if (len == 0 || (*line)[0] == '#') continue;
        switch (fb_parse_csv_row(*line, x, n, &column)) {
        case FB_CSV_OK: return 1;
        case FB_CSV_NOT_A_NUMBER:
            usage_error("line %ld: column %d is not a number", *lineno, column);
            return -1;
        case FB_CSV_NONFINITE:
            usage_error("line %ld: column %d is NaN or inf (or overflows)", *lineno, column);
            return -1;
        case FB_CSV_WRONG_COUNT:
            usage_error("line %ld: expected %d comma-separated numbers", *lineno, n);
            return -1;
        }
        return 1;
    }
    return 0;
}

static void print_row(FILE *out, const double *x, int n)
{
    int i;
    for (i = 0; i < n; ++i) fprintf(out, i ? ",%.17g" : "%.17g", x[i]);
    fputc('\n', out);
}

/* ---- eval / step / model / reference ----------------------------------------------------- */

static int cmd_eval(const options *o)
{
    static const char *IN = "theta2,theta5,omega2,omega5,theta2_ref,theta5_ref,omega2_ref,"
                            "omega5_ref,alpha2_ref,alpha5_ref,int_e2,int_e5";
    fb_gain_file gf;
    char *line = NULL;
    size_t cap = 0;
    long lineno = 0;
    double x[12], y[4];
    int rc = load_gains(o, &gf), r;
    if (rc) return rc;
    if ((rc = read_header(stdin, IN, &line, &cap, &lineno))) goto done;
    printf("tau2,tau5,tau2_sat,tau5_sat\n");
    while ((r = read_row(stdin, x, 12, &line, &cap, &lineno)) == 1) {
        fb_ctc_torque(&gf.model, &gf.gains, x, x + 2, x + 4, x + 6, x + 8, x + 10, y);
        if (gf.controller.saturate)
            fb_saturate(&gf.model, y, y + 2);
        else
            y[2] = y[0], y[3] = y[1];
        print_row(stdout, y, 4);
    }
    rc = r < 0 ? EXIT_USAGE : 0;
done:
    free(line);
    return rc;
}

static int cmd_step(const options *o)
{
    static const char *IN = "theta2,theta5,theta_prev2,theta_prev5,omega_prev2,omega_prev5,"
                            "int_e_prev2,int_e_prev5,tau_cmd_prev2,tau_cmd_prev5,tau_sat_prev2,"
                            "tau_sat_prev5,theta2_ref,theta5_ref,omega2_ref,omega5_ref,"
                            "alpha2_ref,alpha5_ref";
    fb_gain_file gf;
    fb_controller ctl;
    char *line = NULL;
    size_t cap = 0;
    long lineno = 0;
    double x[18], y[12];
    int rc = load_gains(o, &gf), r;
    if (rc) return rc;
    fb_controller_setup(&ctl, &gf);
    if ((rc = read_header(stdin, IN, &line, &cap, &lineno))) goto done;
    printf("theta_m2,theta_m5,omega2,omega5,int_e2,int_e5,tau_cmd2,tau_cmd5,tau_sat2,tau_sat5,"
           "tau_applied2,tau_applied5\n");
    while ((r = read_row(stdin, x, 18, &line, &cap, &lineno)) == 1) {
        fb_controller_state s;
        fb_tick_output out;
        double theta_m[2];
        memcpy(s.theta_prev, x + 2, sizeof s.theta_prev);
        memcpy(s.omega, x + 4, sizeof s.omega);
        memcpy(s.int_e, x + 6, sizeof s.int_e);
        memcpy(s.tau_cmd_prev, x + 8, sizeof s.tau_cmd_prev);
        memcpy(s.tau_sat_prev, x + 10, sizeof s.tau_sat_prev);
        if (gf.controller.quantize)
            fb_quantize(&gf.model, x, theta_m);
        else
            theta_m[0] = x[0], theta_m[1] = x[1];
        fb_controller_step(&ctl, &s, theta_m, x + 12, x + 14, x + 16, &out);
        memcpy(y, out.theta_m, 2 * sizeof(double));
        memcpy(y + 2, out.omega, 2 * sizeof(double));
        memcpy(y + 4, out.int_e, 2 * sizeof(double));
        memcpy(y + 6, out.tau_cmd, 2 * sizeof(double));
        memcpy(y + 8, out.tau_sat, 2 * sizeof(double));
        memcpy(y + 10, out.tau_applied, 2 * sizeof(double));
        print_row(stdout, y, 12);
    }
    rc = r < 0 ? EXIT_USAGE : 0;
done:
    free(line);
    return rc;
}

static int cmd_model(const options *o)
{
    static const char *IN = "theta2,theta5,omega2,omega5,alpha2,alpha5,tau2,tau5,x,y,vx,vy,ax,ay";
    fb_gain_file gf;
    char *line = NULL;
    size_t cap = 0;
    long lineno = 0;
    double in[14], y[44];
    int rc = load_gains(o, &gf), r;
    if (rc) return rc;
    if ((rc = read_header(stdin, IN, &line, &cap, &lineno))) goto done;
    printf("x,y,theta3,theta4,J00,J01,J10,J11,Ji00,Ji01,Ji10,Ji11,Jp00,Jp01,Jp10,Jp11,type1,"
           "type2,M00,M01,M10,M11,Cw2,Cw5,g2,g5,fric2,fric5,tau_id2,tau_id5,alpha_fd2,"
           "alpha_fd5,bias3,bias4,ik2,ik5,iak_theta2,iak_theta5,iak_omega2,iak_omega5,"
           "iak_alpha2,iak_alpha5,q2,q5\n");
    while ((r = read_row(stdin, in, 14, &line, &cap, &lineno)) == 1) {
        const fb_model *m = &gf.model;
        const double *th = in, *w = in + 2, *al = in + 4, *tau = in + 6;
        fb_forward_kinematics(m, th, y);
        fb_passive_angles(m, th, y + 2);
        fb_jacobian(m, th, y + 4);
        fb_inverse_jacobian(m, th, y + 8);
        fb_passive_jacobian(m, th, y + 12);
        fb_singularity_measures(m, th, y + 16, y + 17);
        fb_dynamics_terms(m, th, w, y + 18, y + 22, y + 24);
        fb_friction_torque(&m->act, w, y + 26);
        fb_inverse_dynamics(m, th, w, al, y + 28);
        fb_forward_dynamics(m, th, w, tau, y + 30);
        fb_passive_acceleration_bias(m, th, w, y + 32);
        fb_inverse_kinematics(m, in + 8, NULL, y + 34);
        fb_inverse_acceleration_kinematics(m, in + 8, in + 10, in + 12, y + 36, y + 38, y + 40);
        fb_quantize(m, th, y + 42);
        print_row(stdout, y, 44);
    }
    rc = r < 0 ? EXIT_USAGE : 0;
done:
    free(line);
    return rc;
}

/* The sampled-data rule on rows of gains, settings and drive (parity with
 * fivebar_jax.control.stability.joints_stable_with_drive; latency [s] at most one period,
 * current_time_constant [s]; both 0: the drive-free rule). */
static int cmd_stability(void)
{
    static const char *IN =
        "kp,kv,ki,rate_hz,velocity_cutoff_hz,delay_ticks,latency,current_time_constant";
    char *line = NULL;
    size_t cap = 0;
    long lineno = 0;
    double x[8];
    int rc, r;
    if ((rc = read_header(stdin, IN, &line, &cap, &lineno))) goto done;
    printf("stable\n");
    while ((r = read_row(stdin, x, 8, &line, &cap, &lineno)) == 1) {
        double dt = 1.0 / x[3];
        double a = x[4] > 0.0 ? exp(-2.0 * FB_PI * x[4] * dt) : 0.0;
        int stable = x[6] == 0.0 && x[7] == 0.0
                         ? fb_joint_sampled_data_stable(x[0], x[1], x[2], dt, a, (int)x[5],
                                                        exp(-FB_SAMPLED_DATA_MIN_DECAY_RATE * dt))
                         : fb_joint_drive_stable(x[0], x[1], x[2], dt, a, (int)x[5], x[6] / dt,
                                                 x[7], FB_SAMPLED_DATA_MIN_DECAY_RATE);
        printf("%d\n", stable);
    }
    rc = r < 0 ? EXIT_USAGE : 0;
done:
    free(line);
    return rc;
}

static int cmd_reference(const options *o)
{
    fb_gain_file gf;
    long k, n;
    int rc = load_gains(o, &gf);
    if (rc) return rc;
    n = lround(o->duration * gf.controller.rate_hz);
    printf("t,theta2_ref,theta5_ref,omega2_ref,omega5_ref,alpha2_ref,alpha5_ref\n");
    for (k = 0; k < n; ++k) {
        double row[7];
        row[0] = (double)k / gf.controller.rate_hz;
        fb_circle_reference(&gf.model, &o->circle, row[0], row + 1, row + 3, row + 5);
        print_row(stdout, row, 7);
    }
    return 0;
}

static int cmd_check(const options *o)
{
    fb_error err;
    fb_status st;
    if (o->gains) {
        fb_gain_file gf;
        st = load_checked(o, &gf, &err);
    } else if (o->plant) {
        fb_plant_file pf;
        st = fb_load_plant_file(o->plant, &pf, &err);
    } else if (o->robot) {
        fb_robot_file rf;
        st = fb_load_robot_file(o->robot, &rf, &err);
    } else {
        return usage_error("check needs --gains FILE [--robot ROBOT], --plant FILE or --robot FILE");
    }
    if (st == FB_OK)
        printf("FB_OK\n");
    else
        printf("%s: %s\n", fb_status_name(st), err.message);
    return (int)st;
}

/* ---- run ------------------------------------------------------------------------------- */

typedef struct {
    const fb_model *model;
    fb_circle circle;
    const double *table; /* rows x 6: th2, th5, w2, w5, a2, a5 */
    long rows;
    double rate_hz;      /* of the table's rows */
} reference_source;

static int reference_at(void *ctx, long k, double t, double th[2], double w[2], double a[2])
{
    reference_source *r = (reference_source *)ctx;
    if (r->table) {
        const double *row;
        if (k >= r->rows) return 0;
        row = r->table + 6 * k;
        th[0] = row[0]; th[1] = row[1];
        w[0] = row[2]; w[1] = row[3];
        a[0] = row[4]; a[1] = row[5];
        return 1;
    }
    fb_circle_reference(r->model, &r->circle, t, th, w, a);
    return 1;
}

static int load_reference_table(const char *path, double rate_hz, double **table, long *rows)
{
    static const char *HEADER =
        "t,theta2_ref,theta5_ref,omega2_ref,omega5_ref,alpha2_ref,alpha5_ref";
    FILE *f = fopen(path, "r");
    char *line = NULL;
    size_t cap = 0, n = 0, capacity = 0;
    long lineno = 0;
    double x[7], *buf = NULL;
    int r, rc = 0;
    if (!f) return usage_error("%s: %s", path, strerror(errno));
    if ((rc = read_header(f, HEADER, &line, &cap, &lineno))) goto done;
    while ((r = read_row(f, x, 7, &line, &cap, &lineno)) == 1) {
        int i;
        for (i = 0; i < 7; ++i)
            if (!isfinite(x[i])) {
                rc = usage_error("%s line %ld: NaN or inf", path, lineno);
                goto done;
            }
        if (fabs(x[0] - (double)n / rate_hz) > 1e-9) {
            rc = usage_error("%s line %ld: t = %.17g, expected %.17g (one row per tick at %g Hz)",
                             path, lineno, x[0], (double)n / rate_hz, rate_hz);
            goto done;
        }
        if (n == capacity) {
            double *nb;
            capacity = capacity ? 2 * capacity : 4096;
            nb = (double *)realloc(buf, capacity * 6 * sizeof(double));
            if (!nb) {
                rc = usage_error("%s: out of memory", path);
                goto done;
            }
            buf = nb;
        }
        memcpy(buf + 6 * n, x + 1, 6 * sizeof(double));
        n++;
    }
    if (r < 0) rc = EXIT_USAGE;
    else if (n < 2) rc = usage_error("%s: fewer than 2 reference rows", path);
done:
    free(line);
    fclose(f);
    if (rc) {
        free(buf);
        return rc;
    }
    *table = buf;
    *rows = (long)n;
    return 0;
}

/* Write text through a temporary file in the same folder + rename: never half-written. */
typedef struct {
    FILE *f;
    char tmp[4096];
    const char *path;
} atomic_file;

static int atomic_open(atomic_file *a, const char *path)
{
    const char *slash = strrchr(path, '/');
    size_t dir_len = slash ? (size_t)(slash - path + 1) : 0;
    int fd;
    if (dir_len + 32 + strlen(slash ? slash + 1 : path) >= sizeof a->tmp) return -1;
    memcpy(a->tmp, path, dir_len);
    snprintf(a->tmp + dir_len, sizeof a->tmp - dir_len, ".tmp-%s-XXXXXX", slash ? slash + 1 : path);
    fd = mkstemp(a->tmp);
    if (fd < 0) return -1;
    a->f = fdopen(fd, "w");
    a->path = path;
    if (!a->f) {
        close(fd);
        unlink(a->tmp);
        return -1;
    }
    return 0;
}

static int atomic_commit(atomic_file *a)
{
    int bad = ferror(a->f);
    if (fclose(a->f) != 0) bad = 1;
    if (bad || rename(a->tmp, a->path) != 0) {
        unlink(a->tmp);
        return -1;
    }
    return 0;
}

static void json_string(FILE *f, const char *s)
{
    fputc('"', f);
    for (; *s; ++s) {
        if (*s == '"' || *s == '\\') fputc('\\', f);
        if ((unsigned char)*s < 0x20) continue;
        fputc(*s, f);
    }
    fputc('"', f);
}

static void json_pair(FILE *f, const double v[2])
{
    fprintf(f, "[%.17g, %.17g]", v[0], v[1]);
}

static int write_stats_json(atomic_file *a, const options *o, const fb_gain_file *gf,
                            const fb_loop_stats *s, const char *backend)
{
    FILE *f = a->f;
    double rms[2], sat[2];
    int j;
    for (j = 0; j < 2; ++j) {
        rms[j] = s->ticks_run ? sqrt(s->sse[j] / (double)s->ticks_run) : 0.0;
        sat[j] = (double)s->saturated_ticks[j];
    }
    fprintf(f, "{\n  \"source\": \"fivebar-rt\",\n  \"gains_file\": ");
    json_string(f, o->gains);
    fprintf(f, ",\n  \"backend\": ");
    json_string(f, backend);
    fprintf(f, ",\n  \"reference\": ");
    json_string(f, o->reference);
    fprintf(f, ",\n  \"mode\": \"%s\",\n", o->fast ? "fast" : "realtime");
    fprintf(f, "  \"rate_hz\": %.17g,\n", gf->controller.rate_hz);
    fprintf(f, "  \"units\": {\"t\": \"s\", \"theta\": \"rad\", \"omega\": \"rad/s\", "
               "\"tau\": \"N m\"},\n");
    fprintf(f, "  \"gains\": {\"kp\": ");
    json_pair(f, gf->gains.kp);
    fprintf(f, ", \"kv\": ");
    json_pair(f, gf->gains.kv);
    fprintf(f, ", \"ki\": ");
    json_pair(f, gf->gains.ki);
    fprintf(f, "},\n  \"ticks_requested\": %ld,\n  \"ticks_run\": %ld,\n", s->ticks_requested,
            s->ticks_run);
    fprintf(f, "  \"fault\": \"%s\",\n  \"fault_tick\": %ld,\n", fb_fault_name(s->fault),
            s->fault_tick);
    fprintf(f, "  \"interrupted\": %s,\n  \"stop_mode\": \"%s\",\n  \"stop_tick\": %ld,\n"
               "  \"stop_kind\": \"%s\",\n  \"stopped_tick\": %ld,\n",
            s->interrupted ? "true" : "false",
            gf->limits.stop_mode == FB_STOP_HOLD ? "hold" : "zero", s->stop_tick,
            s->stop_kind == FB_STOP_PATH ? "path" : s->stop_kind == FB_STOP_JOINTS ? "joints"
                                                                                  : "none",
            s->stopped_tick);
    /* on the encoder reading the controller sees (theta_ref - theta_m), never the true link
     * angle that fivebar tune / simulate / montecarlo report as rms_error / max_error */
    fprintf(f, "  \"tracking\": {\"max_error_encoder_reading_rad\": ");
    json_pair(f, s->max_error);
    fprintf(f, ", \"rms_error_encoder_reading_rad\": ");
    json_pair(f, rms);
    fprintf(f, ", \"saturated_ticks\": ");
    json_pair(f, sat);
    fprintf(f, ", \"max_abs_tau_nm\": ");
    json_pair(f, s->max_tau);
    fprintf(f, "},\n  \"loop\": {\n");
    fprintf(f, "    \"sched_fifo\": %s,\n    \"priority\": %d,\n    \"mlockall\": %s,\n",
            s->sched_fifo ? "true" : "false", o->priority, s->mlocked ? "true" : "false");
    fprintf(f, "    \"overruns\": %ld,\n    \"missed_deadlines\": %ld,\n    \"late_ticks\": %ld,\n",
            s->overruns, s->missed_deadlines, s->late_ticks);
    if (o->fast) {
        fprintf(f, "    \"latency_ns\": null,\n    \"period_jitter_ns\": null,\n");
    } else {
        fprintf(f, "    \"latency_ns\": {\"min\": %lld, \"mean\": %.1f, \"p50\": %.0f, "
                   "\"p99\": %.0f, \"p999\": %.0f, \"max\": %lld},\n",
                (long long)s->latency_min,
                s->ticks_run ? s->latency_sum / (double)s->ticks_run : 0.0,
                fb_stats_latency_percentile(s, 0.5), fb_stats_latency_percentile(s, 0.99),
                fb_stats_latency_percentile(s, 0.999), (long long)s->latency_max);
        fprintf(f, "    \"period_jitter_ns\": {\"rms\": %.1f, \"max_abs\": %lld},\n",
                s->jitter_count ? sqrt(s->jitter_sum_sq / (double)s->jitter_count) : 0.0,
                (long long)s->jitter_max_abs);
    }
    fprintf(f, "    \"tick_ns\": {\"min\": %lld, \"mean\": %.1f, \"p50\": %.0f, \"p99\": %.0f, "
               "\"max\": %lld},\n",
            (long long)s->tick_min, s->ticks_run ? s->tick_sum / (double)s->ticks_run : 0.0,
            fb_stats_tick_percentile(s, 0.5), fb_stats_tick_percentile(s, 0.99),
            (long long)s->tick_max);
    fprintf(f, "    \"warnings\": ");
    json_string(f, s->warnings);
    fprintf(f, "\n  }\n}\n");
    if (atomic_commit(a) != 0) return usage_error("%s: write failed", a->path);
    return 0;
}

static void on_signal(int sig)
{
    (void)sig;
    fb_loop_request_stop();
}

/* Every tick of the reference before the loop moves the robot: finite, reachable (assemblable,
 * singularity measures above the margin), within max_velocity, continuous (no step larger than
 * max_velocity allows in a tick) and starting at the robot (within tracking_error_limit of the
 * start-up reading). A circle partly outside the workspace is refused here, not mid-path. */
static int check_reference(const options *o, const fb_gain_file *gf, reference_source *ref,
                           long ticks, const double start[2])
{
    const fb_limits *lim = &gf->limits;
    const double dt = 1.0 / gf->controller.rate_hz;
    double prev[2] = {0.0, 0.0};
    long k;
    for (k = 0; k < ticks; ++k) {
        double th[2], w[2], a[2], type1, type2, t = (double)k / gf->controller.rate_hz;
        int j;
        if (!reference_at(ref, k, t, th, w, a)) break;
        if (!(isfinite(th[0]) && isfinite(th[1]) && isfinite(w[0]) && isfinite(w[1])
              && isfinite(a[0]) && isfinite(a[1])))
            return usage_error("reference %s, tick %ld (t = %g s): not reachable (outside the "
                               "workspace, NaN or inf); nothing moved", o->reference, k, t);
        fb_singularity_measures(&gf->model, th, &type1, &type2);
        if (!(type1 >= lim->singularity_margin && type2 >= lim->singularity_margin))
            return usage_error("reference %s, tick %ld (t = %g s): singularity measures %.3g, "
                               "%.3g below the margin %g; nothing moved", o->reference, k, t,
                               type1, type2, lim->singularity_margin);
        for (j = 0; j < 2; ++j) {
            if (!(fabs(w[j]) <= lim->max_velocity[j]))
                return usage_error("reference %s, tick %ld (t = %g s): omega%d_ref = %g rad/s "
                                   "beyond max_velocity %g; nothing moved", o->reference, k, t,
                                   j == 0 ? 2 : 5, w[j], lim->max_velocity[j]);
            if (k > 0 && !(fabs(th[j] - prev[j]) <= lim->max_velocity[j] * dt))
                return usage_error("reference %s, tick %ld (t = %g s): theta%d_ref jumps %g rad "
                                   "in one tick (max_velocity allows %g); nothing moved",
                                   o->reference, k, t, j == 0 ? 2 : 5, th[j] - prev[j],
                                   lim->max_velocity[j] * dt);
            if (k == 0 && !(fabs(th[j] - start[j]) <= lim->tracking_error_limit[j]))
                return usage_error("reference %s starts %g rad from the robot at joint %d "
                                   "(tracking_error_limit %g); nothing moved", o->reference,
                                   th[j] - start[j], j == 0 ? 2 : 5, lim->tracking_error_limit[j]);
            prev[j] = th[j];
        }
    }
    return 0;
}

/* The injected reference fault wraps the checked reference. */
typedef struct {
    reference_source *inner;
    long jump_at;
    double jump;
} injected_reference;

static int injected_reference_at(void *ctx, long k, double t, double th[2], double w[2],
                                 double a[2])
{
    injected_reference *r = (injected_reference *)ctx;
    if (!reference_at(r->inner, k, t, th, w, a)) return 0;
    if (r->jump_at >= 0 && k >= r->jump_at) th[0] += r->jump;
    return 1;
}

/* The reference's path at path time s (fb_path_fn): the circle at t = s; a table by cubic
 * Hermite interpolation of its angles and rates between the rows around s (accelerations
 * linear), defined from its first row to its last. */
static int reference_path(void *ctx, double s, double th[2], double w[2], double a[2])
{
    reference_source *r = (reference_source *)ctx;
    if (!(s >= 0.0)) return 0;
    if (r->table) {
        double x = s * r->rate_hz, u, h00, h10, h01, h11, d00, d10, d01, d11;
        long i = (long)floor(x);
        const double *p, *q;
        int j;
        if (i >= r->rows - 1) {
            if (i > r->rows - 1 || x > (double)i) return 0;
            i = r->rows - 2; /* s on the last row */
        }
        p = r->table + 6 * i;
        q = p + 6;
        u = x - (double)i;
        h00 = (1.0 + 2.0 * u) * (1.0 - u) * (1.0 - u);
        h10 = u * (1.0 - u) * (1.0 - u);
        h01 = u * u * (3.0 - 2.0 * u);
        h11 = u * u * (u - 1.0);
        d00 = 6.0 * u * (u - 1.0);
        d10 = (1.0 - u) * (1.0 - 3.0 * u);
        d01 = -d00;
        d11 = u * (3.0 * u - 2.0);
        for (j = 0; j < 2; ++j) {
            double dt = 1.0 / r->rate_hz;
            th[j] = h00 * p[j] + h10 * dt * p[2 + j] + h01 * q[j] + h11 * dt * q[2 + j];
            w[j] = (d00 * p[j] + d01 * q[j]) / dt + d10 * p[2 + j] + d11 * q[2 + j];
            a[j] = (1.0 - u) * p[4 + j] + u * q[4 + j];
        }
        return 1;
    }
    fb_circle_reference(r->model, &r->circle, s, th, w, a);
    return 1;
}

static int injected_reference_path(void *ctx, double s, double th[2], double w[2], double a[2])
{
    injected_reference *r = (injected_reference *)ctx;
    if (!reference_path(r->inner, s, th, w, a)) return 0;
    if (r->jump_at >= 0 && s * r->inner->rate_hz >= (double)r->jump_at - 1e-9) th[0] += r->jump;
    return 1;
}

/* The outputs of a run, opened (and so checked) before it starts. */
typedef struct {
    atomic_file log, truth, stats;
    int have_log, have_truth, have_stats;
    char stats_path[4096];
} run_outputs;

static int same_path(const char *a, const char *b) { return a && b && strcmp(a, b) == 0; }

static int open_outputs(const options *o, run_outputs *out)
{
    memset(out, 0, sizeof *out);
    if (o->stats) {
        snprintf(out->stats_path, sizeof out->stats_path, "%s", o->stats);
    } else if (o->log) {
        /* the log's sidecar NAME.json, unless that is the log itself (--log out.json) */
        const char *dot = strrchr(o->log, '.'), *slash = strrchr(o->log, '/');
        size_t stem = (dot && (!slash || dot > slash)) ? (size_t)(dot - o->log) : strlen(o->log);
        snprintf(out->stats_path, sizeof out->stats_path, "%.*s.json", (int)stem, o->log);
        if (same_path(out->stats_path, o->log))
            snprintf(out->stats_path, sizeof out->stats_path, "%.*s.stats.json", (int)stem,
                     o->log);
    }
    if (same_path(o->log, o->truth) || same_path(o->log, out->stats_path)
        || same_path(o->truth, out->stats_path))
        return usage_error("--log, --truth and --stats must name different files");
    if (o->log) {
        if (atomic_open(&out->log, o->log) != 0)
            return usage_error("%s: cannot create (%s)", o->log, strerror(errno));
        out->have_log = 1;
    }
    if (o->truth) {
        if (atomic_open(&out->truth, o->truth) != 0)
            return usage_error("%s: cannot create (%s)", o->truth, strerror(errno));
        out->have_truth = 1;
    }
    if (out->stats_path[0]) {
        if (atomic_open(&out->stats, out->stats_path) != 0)
            return usage_error("%s: cannot create (%s)", out->stats_path, strerror(errno));
        out->have_stats = 1;
    }
    return 0;
}

static void discard_outputs(run_outputs *out)
{
    atomic_file *files[3];
    int have[3], i;
    files[0] = &out->log, files[1] = &out->truth, files[2] = &out->stats;
    have[0] = out->have_log, have[1] = out->have_truth, have[2] = out->have_stats;
    for (i = 0; i < 3; ++i)
        if (have[i]) {
            fclose(files[i]->f);
            unlink(files[i]->tmp);
        }
    out->have_log = out->have_truth = out->have_stats = 0;
}

static int write_table_to(atomic_file *a, const char *comment, const char *header,
                          const double *data, long rows, int cols)
{
    long k;
    if (comment) fprintf(a->f, "%s", comment);
    fprintf(a->f, "%s\n", header);
    for (k = 0; k < rows; ++k) print_row(a->f, data + (size_t)k * cols, cols);
    if (atomic_commit(a) != 0) return usage_error("%s: write failed", a->path);
    return 0;
}

static int cmd_run(const options *o)
{
    static fb_loop_stats stats; /* large: histograms */
    static fb_controller ctl;
    static fb_sim_backend sim;
    static fb_gain_file gf;
    static fb_plant_file pf;
    fb_hw hw;
    fb_loop_config cfg;
    reference_source ref;
    injected_reference inj;
    run_outputs out;
    double *table = NULL, *log = NULL, *truth = NULL, theta0[2], omega0[2] = {0.0, 0.0};
    double th_r[2], w_r[2], a_r[2], reading[2];
    long rows = 0, ticks, capacity;
    fb_model plant_model;
    int rc, j, sim_backend = strcmp(o->backend, "sim") == 0, hw_open = 0;

    memset(&out, 0, sizeof out);
    if (!sim_backend && strcmp(o->backend, "epos2") != 0)
        return usage_error("--backend must be sim or epos2, got '%s'", o->backend);
    if (!sim_backend && !o->robot)
        return usage_error("--backend epos2 needs --robot ROBOT.toml (the robot's name and model "
                           "hash, which the gain file must match)");
    if (!sim_backend && (o->injecting || o->truth || o->plant))
        return usage_error("fault injection, --truth and --plant need the simulated robot "
                           "(--backend sim)");
    if ((rc = load_gains(o, &gf))) return rc;

    memset(&ref, 0, sizeof ref);
    ref.model = &gf.model;
    ref.circle = o->circle;
    ref.rate_hz = gf.controller.rate_hz;
    if (strcmp(o->reference, "circle") != 0) {
        if ((rc = load_reference_table(o->reference, gf.controller.rate_hz, &table, &rows)))
            return rc;
        ref.table = table;
        ref.rows = rows;
    }
    ticks = table && !o->have_duration ? rows : lround(o->duration * gf.controller.rate_hz);
    if (table && ticks > rows) {
        rc = usage_error("%s has %ld ticks, fewer than --duration %g s needs (%ld)",
                         o->reference, rows, o->duration, ticks);
        goto done;
    }
    if (ticks < 1) {
        rc = usage_error("--duration gives no tick");
        goto done;
    }
    /* the log holds the run plus the longest controlled stop */
    fb_controller_setup(&ctl, &gf);
    capacity = ticks + (long)ceil(fb_controller_longest_stop(&ctl) * gf.controller.rate_hz) + 4;

    plant_model = gf.model;
    if (o->plant) {
        fb_error err;
        if (fb_load_plant_file(o->plant, &pf, &err) != FB_OK) {
            rc = usage_error("%s: %s [%s]", o->plant, err.message, fb_status_name(err.code));
            goto done;
        }
        plant_model = pf.model;
    }
    if (o->payload >= 0) plant_model.payload_mass = o->payload;
    reference_at(&ref, 0, 0.0, th_r, w_r, a_r);
    for (j = 0; j < 2; ++j) {
        theta0[j] = o->have_theta0 ? o->theta0[j] : th_r[j];
        if (o->have_omega0) omega0[j] = o->omega0[j];
    }
    if ((rc = open_outputs(o, &out))) goto done;

    /* everything the loop writes is allocated and touched now */
    if (o->log) {
        log = (double *)calloc((size_t)capacity * FB_LOG_COLUMNS, sizeof(double));
        if (!log) {
            rc = usage_error("cannot allocate the log for %ld ticks", capacity);
            goto done;
        }
    }
    if (sim_backend) {
        if (o->truth) {
            truth = (double *)calloc((size_t)capacity * 5, sizeof(double));
            if (!truth) {
                rc = usage_error("cannot allocate the truth log");
                goto done;
            }
        }
        sim.truth = truth;
        sim.truth_capacity = truth ? capacity : 0;
        sim.faults = o->faults;
        fb_hw_sim_open(&hw, &sim, &plant_model,
                       strcmp(o->integrator, "euler") == 0 ? FB_INTEGRATOR_EULER
                                                           : FB_INTEGRATOR_RK4,
                       o->substeps, theta0, omega0, gf.controller.rate_hz);
    } else {
        char msg[256];
        if (fb_hw_epos2_open(&hw, o->device, msg, sizeof msg) != FB_HW_OK) {
            fprintf(stderr, "fivebar-rt: error: %s\n", msg);
            rc = EXIT_HW;
            goto done;
        }
    }
    hw_open = 1;

    fb_controller_setup(&ctl, &gf);
    if (hw.read_encoders(hw.ctx, reading) != FB_HW_OK) {
        rc = usage_error("no encoder reading at start-up");
        goto done;
    }
    fb_controller_init(&ctl, reading);
    if ((rc = check_reference(o, &gf, &ref, ticks, ctl.state.theta_prev))) goto done;
    if (sim_backend) {
        /* the start-up read is not a tick: the plant's record starts with the loop */
        sim.reads = 0;
        sim.truth_rows = 0;
    }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);

    inj.inner = &ref;
    inj.jump_at = o->reference_jump_at;
    inj.jump = o->reference_jump;
    fb_controller_set_path(&ctl, injected_reference_path, &inj);
    memset(&cfg, 0, sizeof cfg);
    cfg.ticks = ticks;
    cfg.log_capacity = capacity;
    cfg.fast = o->fast;
    cfg.realtime = o->realtime;
    cfg.priority = o->priority;
    cfg.log = log;
    fb_loop_run(&cfg, &ctl, &hw, injected_reference_at, &inj, &stats);
    hw.close(hw.ctx);
    hw_open = 0;

    if (out.have_log) {
        char comment[1024];
        snprintf(comment, sizeof comment,
                 "# fivebar-rt run: gains %s, backend %s, reference %s, %g Hz\n"
                 "# theta: encoder reading; omega: velocity estimate; tau: applied torque\n",
                 o->gains, hw.name, o->reference, gf.controller.rate_hz);
        out.have_log = 0;
        rc = write_table_to(&out.log, comment,
                            "t,theta2,theta5,tau2,tau5,omega2,omega5,theta2_ref,theta5_ref,"
                            "omega2_ref,omega5_ref,alpha2_ref,alpha5_ref",
                            log, stats.ticks_run, FB_LOG_COLUMNS);
        if (rc) goto done;
    }
    if (out.have_truth) {
        out.have_truth = 0;
        rc = write_table_to(&out.truth, "# fivebar-rt simulated robot: true state at each tick\n",
                            "t,theta2,theta5,omega2,omega5", truth, sim.truth_rows, 5);
        if (rc) goto done;
    }
    if (out.have_stats) {
        out.have_stats = 0;
        rc = write_stats_json(&out.stats, o, &gf, &stats, hw.name);
        if (rc) goto done;
    }

    printf("fivebar-rt: %ld of %ld ticks at %g Hz on %s (%s%s)\n", stats.ticks_run, ticks,
           gf.controller.rate_hz, hw.name, o->fast ? "fast, no sleeping" : "real time",
           o->fast ? "" : (stats.sched_fifo ? ", SCHED_FIFO" : ", normal scheduling"));
    printf("tracking (encoder reading): max |theta_ref - theta_m| = %.3g, %.3g rad; "
           "rms %.3g, %.3g rad; "
           "max |tau| = %.3g, %.3g N m\n",
           stats.max_error[0], stats.max_error[1],
           stats.ticks_run ? sqrt(stats.sse[0] / (double)stats.ticks_run) : 0.0,
           stats.ticks_run ? sqrt(stats.sse[1] / (double)stats.ticks_run) : 0.0,
           stats.max_tau[0], stats.max_tau[1]);
    if (!o->fast)
        printf("loop: %ld overruns, %ld missed deadlines; wake-up latency median %.0f us, "
               "p99 %.0f us, max %.1f us; period jitter max %.1f us\n",
               stats.overruns, stats.missed_deadlines,
               fb_stats_latency_percentile(&stats, 0.5) / 1e3,
               fb_stats_latency_percentile(&stats, 0.99) / 1e3, (double)stats.latency_max / 1e3,
               (double)stats.jitter_max_abs / 1e3);
    printf("tick: median %.2f us, max %.2f us (read, reference, CTC, saturation, write)\n",
           fb_stats_tick_percentile(&stats, 0.5) / 1e3, (double)stats.tick_max / 1e3);
    if (out.stats_path[0]) printf("statistics: %s\n", out.stats_path);
    if (stats.fault != FB_FAULT_NONE) {
        fprintf(stderr, "fivebar-rt: fault at tick %ld: %s (%s; zero torque from tick %ld, "
                "fault latched)\n", stats.fault_tick, fb_fault_name(stats.fault),
                !FB_FAULT_CONTROLLED_STOP[stats.fault] ? "zero-torque stop"
                : stats.stop_kind == FB_STOP_PATH      ? "controlled stop along the path"
                                                       : "controlled stop per joint",
                stats.stopped_tick);
        rc = EXIT_FAULT;
    } else if (stats.interrupted) {
        fprintf(stderr, "fivebar-rt: interrupted at tick %ld: controlled stop, zero torque "
                "from tick %ld\n", stats.stop_tick, stats.stopped_tick);
        rc = EXIT_INTERRUPTED;
    }
done:
    if (hw_open) hw.close(hw.ctx);
    discard_outputs(&out);
    free(table);
    free(log);
    free(truth);
    return rc;
}

int main(int argc, char **argv)
{
    options o;
    int rc;
    if (argc >= 2 && (strcmp(argv[1], "help") == 0 || strcmp(argv[1], "--help") == 0
                      || strcmp(argv[1], "-h") == 0)) {
        fputs(USAGE, stdout);
        return 0;
    }
    if ((rc = parse_options(argc, argv, &o))) return rc;
    if (strcmp(o.command, "run") == 0) return cmd_run(&o);
    if (strcmp(o.command, "eval") == 0) return cmd_eval(&o);
    if (strcmp(o.command, "step") == 0) return cmd_step(&o);
    if (strcmp(o.command, "model") == 0) return cmd_model(&o);
    if (strcmp(o.command, "reference") == 0) return cmd_reference(&o);
    if (strcmp(o.command, "check") == 0) return cmd_check(&o);
    if (strcmp(o.command, "stability") == 0) return cmd_stability();
    return usage_error("unknown command '%s' (try: fivebar-rt help)", o.command);
}
