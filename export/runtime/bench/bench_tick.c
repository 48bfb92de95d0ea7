/* Benchmark of one control tick of the runtime: read the encoders (a table of readings along one
 * revolution of the paper's circle, as a hardware read would return them), fb_controller_tick
 * (quantise, safety checks, CTC by inverse dynamics of the model, saturation) and write the
 * torques. Times batches of ticks with CLOCK_MONOTONIC and prints JSON with the median, min and
 * quartiles of ns per tick.
 *
 *   bench_tick GAINS.toml [--batches N] [--batch-size N] */
#define _POSIX_C_SOURCE 200809L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fivebar/fivebar.h"
#include "fivebar/rt.h"

#define STATES 4000 /* one revolution of the 4 s circle at 1 kHz: the table wraps smoothly */

static double readings[STATES][2], refs[STATES][6];
static volatile double sink[2];

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

typedef struct {
    long i;
} table_encoders;

static fb_hw_status table_read(void *ctx, double theta[2])
{
    table_encoders *t = (table_encoders *)ctx;
    theta[0] = readings[t->i][0];
    theta[1] = readings[t->i][1];
    return FB_HW_OK;
}

static fb_hw_status sink_write(void *ctx, const double tau[2])
{
    (void)ctx;
    sink[0] = tau[0];
    sink[1] = tau[1];
    return FB_HW_OK;
}

int main(int argc, char **argv)
{
    fb_gain_file gf;
    fb_error err;
    fb_controller ctl;
    fb_circle circle;
    fb_hw hw;
    table_encoders enc = {0};
    long batches = 2000, batch = 1000, b, k, faults = 0;
    double *per_tick, clock_ns;
    int i;
    if (argc < 2) {
        fprintf(stderr, "usage: bench_tick GAINS.toml [--batches N] [--batch-size N]\n");
        return 2;
    }
    for (i = 2; i + 1 < argc; i += 2) {
        if (strcmp(argv[i], "--batches") == 0) batches = atol(argv[i + 1]);
        else if (strcmp(argv[i], "--batch-size") == 0) batch = atol(argv[i + 1]);
    }
    if (batches < 1 || batch < 1) return 2;
    if (fb_load_gain_file(argv[1], &gf, &err) != FB_OK) {
        fprintf(stderr, "bench_tick: %s: %s\n", argv[1], err.message);
        return 2;
    }
    fb_circle_paper(&circle);
    for (k = 0; k < STATES; ++k) {
        double t = 1.0 + (double)k / gf.controller.rate_hz; /* after the ramp */
        fb_circle_reference(&gf.model, &circle, t, refs[k], refs[k] + 2, refs[k] + 4);
        readings[k][0] = refs[k][0] + 1e-4 * ((double)(k % 7) - 3.0) / 3.0;
        readings[k][1] = refs[k][1] - 1e-4 * ((double)(k % 5) - 2.0) / 2.0;
    }
    hw.ctx = &enc;
    hw.read_encoders = table_read;
    hw.write_torques = sink_write;
    fb_controller_setup(&ctl, &gf);
    fb_controller_init(&ctl, readings[0]);

    per_tick = (double *)malloc((size_t)batches * sizeof(double));
    if (!per_tick) return 2;
    {
        /* cost of the clock itself, for reference */
        int64_t t0 = now_ns(), t1;
        for (k = 0; k < 100000; ++k) t1 = now_ns();
        t1 = now_ns();
        clock_ns = (double)(t1 - t0) / 100001.0;
    }
    for (b = -10; b < batches; ++b) { /* 10 warm-up batches */
        int64_t t0 = now_ns(), t1;
        for (k = 0; k < batch; ++k) {
            double theta[2];
            fb_tick_output out;
            const double *r;
            fb_hw_status st;
            enc.i = (enc.i + 1) % STATES;
            r = refs[enc.i];
            st = hw.read_encoders(hw.ctx, theta);
            if (fb_controller_tick(&ctl, theta, st == FB_HW_OK, r, r + 2, r + 4, &out) != FB_FAULT_NONE) {
                faults++;
                fb_controller_init(&ctl, theta);
            }
            hw.write_torques(hw.ctx, out.tau_applied);
        }
        t1 = now_ns();
        if (b >= 0) per_tick[b] = (double)(t1 - t0) / (double)batch;
    }
    qsort(per_tick, (size_t)batches, sizeof(double), cmp);
    printf("{\"benchmark\": \"fivebar-rt control tick\", \"what\": \"read encoders + "
           "fb_controller_tick (quantise, safety checks, CTC, saturation) + write torques\", "
           "\"batches\": %ld, \"batch_size\": %ld, \"median_ns\": %.2f, \"min_ns\": %.2f, "
           "\"p25_ns\": %.2f, \"p75_ns\": %.2f, \"max_ns\": %.2f, \"clock_gettime_ns\": %.2f, "
           "\"faults\": %ld}\n",
           batches, batch, per_tick[batches / 2], per_tick[0], per_tick[batches / 4],
           per_tick[(3 * batches) / 4], per_tick[batches - 1], clock_ns, faults);
    free(per_tick);
    return faults ? 1 : 0;
}
