/* The MuJoCo C peer of benchmarks/bench_rollout.py: the closed loop as a user would write it
 * in C for throughput. MuJoCo's C engine steps the five-bar's MJCF (fivebar_jax.sim.plants.mjcf)
 * and the runtime's controller (fb_controller_tick of export/runtime: quantise, safety checks,
 * CTC by inverse dynamics, integral with anti-windup, saturation) closes the loop at every
 * control tick; one MjData per thread, the batch of rollouts split over POSIX threads.
 *
 *   mujoco_c_peer MODEL.xml GAINS.toml REFERENCE.bin OFFSETS.bin
 *                 [--threads N] [--repeats R] [--sse OUT.bin] [--cold-start 1]
 *
 * REFERENCE.bin: T rows of 6 float64 (theta2, theta5, omega2, omega5, alpha2, alpha5), one per
 * tick; OFFSETS.bin: B rows of 2 float64, rollout b starts at rest at theta_ref[0] + offset b
 * (the loop assembled by fb_passive_angles). Each tick: read (theta2, theta5) from qpos,
 * fb_controller_tick, add the squared tracking error of the true angle to the rollout's sse,
 * hold the applied torque in ctrl for dt / timestep calls of mj_step. Prints one JSON line
 * (best wall time of R repeats of the whole batch, steps/s = B T / seconds); --sse writes the
 * (B, 2) sse as float64 for the parity check against the Python MuJoCo C plant. --cold-start 1
 * zeroes MuJoCo's solver warm start (qacc_warmstart) before every tick, as that plant does (its
 * mjSTATE_FULLPHYSICS state vector holds no warm start); a C user keeps it (the default). */
#define _POSIX_C_SOURCE 200809L
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <mujoco/mujoco.h>

#include "fivebar/fivebar.h"

typedef struct {
    const mjModel *model;
    const fb_gain_file *gains;
    const double *reference; /* (T, 6) */
    const double *offsets;   /* (B, 2) */
    double *sse;             /* (B, 2) out */
    long ticks, first, count;
    int nstep, cold_start;
    long faults;
} job;

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void *run_slice(void *arg)
{
    job *jb = (job *)arg;
    const mjModel *m = jb->model;
    mjData *d = mj_makeData(m); /* this thread's own MjData */
    fb_controller ctl;
    long b, k;
    int s;
    jb->faults = 0;
    if (!d) return NULL;
    fb_controller_setup(&ctl, jb->gains);
    for (b = jb->first; b < jb->first + jb->count; ++b) {
        double theta[2], th34[2], sse[2] = {0.0, 0.0};
        fb_fault fault = FB_FAULT_NONE;
        const double *r0 = jb->reference;
        theta[0] = r0[0] + jb->offsets[2 * b];
        theta[1] = r0[1] + jb->offsets[2 * b + 1];
        fb_passive_angles(&jb->gains->model, theta, th34);
        mj_resetData(m, d);
        /* qpos order of the MJCF: joint2, joint3 (relative to link 2), joint5, joint4 */
        d->qpos[0] = theta[0];
        d->qpos[1] = th34[0] - theta[0];
        d->qpos[2] = theta[1];
        d->qpos[3] = th34[1] - theta[1];
        fb_controller_init(&ctl, theta);
        for (k = 0; k < jb->ticks; ++k) {
            const double *r = jb->reference + 6 * k;
            fb_tick_output out;
            double e0, e1;
            theta[0] = d->qpos[0];
            theta[1] = d->qpos[2];
            fault = fb_controller_tick(&ctl, theta, 1, r, r + 2, r + 4, &out);
            e0 = r[0] - theta[0];
            e1 = r[1] - theta[1];
            sse[0] += e0 * e0;
            sse[1] += e1 * e1;
            d->ctrl[0] = out.tau_applied[0];
            d->ctrl[1] = out.tau_applied[1];
            if (jb->cold_start) mju_zero(d->qacc_warmstart, m->nv);
            for (s = 0; s < jb->nstep; ++s) mj_step(m, d);
        }
        if (fault != FB_FAULT_NONE) jb->faults++; /* latched: zero torque from then on */
        jb->sse[2 * b] = sse[0];
        jb->sse[2 * b + 1] = sse[1];
    }
    mj_deleteData(d);
    return NULL;
}

static double *read_doubles(const char *path, long *n)
{
    FILE *f = fopen(path, "rb");
    double *buf;
    long bytes;
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    bytes = ftell(f);
    fseek(f, 0, SEEK_SET);
    buf = (double *)malloc((size_t)(bytes > 0 ? bytes : 8));
    if (!buf || bytes % 8 || fread(buf, 1, (size_t)bytes, f) != (size_t)bytes) {
        free(buf);
        fclose(f);
        return NULL;
    }
    fclose(f);
    *n = bytes / 8;
    return buf;
}

int main(int argc, char **argv)
{
    char error[1000] = "";
    mjModel *m;
    fb_gain_file gf;
    fb_error ferr;
    double *ref, *offs, *sse, best = INFINITY;
    long nref, noffs, ticks, batch, faults = 0;
    int threads = 1, repeats = 3, cold_start = 0, i, rep, nstep;
    const char *sse_path = NULL;
    pthread_t *tid;
    job *jobs;
    if (argc < 5) {
        fprintf(stderr, "usage: mujoco_c_peer MODEL.xml GAINS.toml REFERENCE.bin OFFSETS.bin "
                        "[--threads N] [--repeats R] [--sse OUT.bin] [--cold-start 1]\n");
        return 2;
    }
    for (i = 5; i + 1 < argc; i += 2) {
        if (strcmp(argv[i], "--threads") == 0) threads = atoi(argv[i + 1]);
        else if (strcmp(argv[i], "--repeats") == 0) repeats = atoi(argv[i + 1]);
        else if (strcmp(argv[i], "--sse") == 0) sse_path = argv[i + 1];
        else if (strcmp(argv[i], "--cold-start") == 0) cold_start = atoi(argv[i + 1]);
        else {
            fprintf(stderr, "mujoco_c_peer: unknown option %s\n", argv[i]);
            return 2;
        }
    }
    if (threads < 1 || repeats < 1) return 2;
    m = mj_loadXML(argv[1], NULL, error, sizeof error);
    if (!m) {
        fprintf(stderr, "mujoco_c_peer: %s: %s\n", argv[1], error);
        return 2;
    }
    if (m->nq != 4 || m->nu != 2) {
        fprintf(stderr, "mujoco_c_peer: %s is not the five-bar MJCF\n", argv[1]);
        return 2;
    }
    if (fb_load_gain_file(argv[2], &gf, &ferr) != FB_OK) {
        fprintf(stderr, "mujoco_c_peer: %s: %s\n", argv[2], ferr.message);
        return 2;
    }
    ref = read_doubles(argv[3], &nref);
    offs = read_doubles(argv[4], &noffs);
    if (!ref || !offs || nref % 6 || noffs % 2 || nref == 0 || noffs == 0) {
        fprintf(stderr, "mujoco_c_peer: bad reference or offsets file\n");
        return 2;
    }
    ticks = nref / 6;
    batch = noffs / 2;
    nstep = (int)lround(1.0 / (gf.controller.rate_hz * m->opt.timestep));
    if (nstep < 1 || fabs(nstep * m->opt.timestep * gf.controller.rate_hz - 1.0) > 1e-9) {
        fprintf(stderr, "mujoco_c_peer: the control period is not a whole number of "
                        "timesteps\n");
        return 2;
    }
    if (threads > batch) threads = (int)batch;
    sse = (double *)calloc((size_t)(2 * batch), sizeof(double));
    tid = (pthread_t *)malloc((size_t)threads * sizeof(pthread_t));
    jobs = (job *)calloc((size_t)threads, sizeof(job));
    if (!sse || !tid || !jobs) return 2;
    for (i = 0; i < threads; ++i) { /* contiguous slices of the batch, sizes within one */
        jobs[i].model = m;
        jobs[i].gains = &gf;
        jobs[i].reference = ref;
        jobs[i].offsets = offs;
        jobs[i].sse = sse;
        jobs[i].ticks = ticks;
        jobs[i].nstep = nstep;
        jobs[i].cold_start = cold_start;
        jobs[i].first = batch * i / threads;
        jobs[i].count = batch * (i + 1) / threads - jobs[i].first;
    }
    for (rep = 0; rep < repeats; ++rep) {
        double t0 = now_s(), sec;
        for (i = 0; i < threads; ++i)
            if (pthread_create(&tid[i], NULL, run_slice, &jobs[i]) != 0) return 2;
        for (i = 0; i < threads; ++i) pthread_join(tid[i], NULL);
        sec = now_s() - t0;
        if (sec < best) best = sec;
    }
    for (i = 0; i < threads; ++i) faults += jobs[i].faults;
    if (sse_path) {
        FILE *f = fopen(sse_path, "wb");
        if (!f || fwrite(sse, sizeof(double), (size_t)(2 * batch), f) != (size_t)(2 * batch))
            return 2;
        fclose(f);
    }
    printf("{\"batch\": %ld, \"ticks\": %ld, \"threads\": %d, \"repeats\": %d, "
           "\"mj_steps_per_tick\": %d, \"timestep\": %.17g, \"integrator\": %d, "
           "\"seconds\": %.9g, \"steps_per_s\": %.9g, \"faults\": %ld, \"mujoco\": \"%s\"}\n",
           batch, ticks, threads, repeats, nstep, m->opt.timestep, m->opt.integrator, best,
           (double)batch * (double)ticks / best, faults, mj_versionString());
    mj_deleteModel(m);
    free(ref);
    free(offs);
    free(sse);
    free(tid);
    free(jobs);
    return 0;
}
