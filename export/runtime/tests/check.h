/* Minimal test harness of the C tests: CHECK(cond, fmt, ...) counts failures; each test program
 * ends with `return check_report("name");`, which prints "N passed, N failed". */
#ifndef FIVEBAR_TESTS_CHECK_H
#define FIVEBAR_TESTS_CHECK_H

#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#if defined(__GNUC__)
#define TEST_UNUSED __attribute__((unused))
#else
#define TEST_UNUSED
#endif

static long checks_passed = 0, checks_failed = 0;

#define CHECK(cond, ...)                                                                       \
    do {                                                                                       \
        if (cond) {                                                                            \
            checks_passed++;                                                                   \
        } else {                                                                               \
            checks_failed++;                                                                   \
            if (checks_failed <= 20) {                                                         \
                fprintf(stderr, "%s:%d: CHECK(%s) failed: ", __FILE__, __LINE__, #cond);       \
                fprintf(stderr, __VA_ARGS__);                                                  \
                fprintf(stderr, "\n");                                                         \
            }                                                                                  \
        }                                                                                      \
    } while (0)

#define CHECK_CLOSE(a, b, tol, what)                                                           \
    CHECK(fabs((a) - (b)) <= (tol), "%s: %.17g vs %.17g (diff %.3g > %.3g)", what, (double)(a), \
          (double)(b), fabs((a) - (b)), (double)(tol))

TEST_UNUSED static int check_report(const char *name)
{
    printf("%s: %ld passed, %ld failed\n", name, checks_passed, checks_failed);
    return checks_failed ? 1 : 0;
}

/* Deterministic uniform numbers in [lo, hi). */
static unsigned long long test_rng = 88172645463325252ull;
TEST_UNUSED static double uniform(double lo, double hi)
{
    test_rng ^= test_rng << 13;
    test_rng ^= test_rng >> 7;
    test_rng ^= test_rng << 17;
    return lo + (hi - lo) * (double)(test_rng >> 11) / 9007199254740992.0;
}

#include "fivebar/fivebar.h"

TEST_UNUSED static fb_gain_file load_or_die(const char *path)
{
    fb_gain_file gf;
    fb_error err;
    if (fb_load_gain_file(path, &gf, &err) != FB_OK) {
        fprintf(stderr, "cannot load %s: %s\n", path, err.message);
        exit(2);
    }
    return gf;
}

/* A random configuration of the working mode, away from singularities: theta from IK of a
 * random point of the paper's workspace. */
TEST_UNUSED static void random_configuration(const fb_model *m, double th[2])
{
    for (;;) {
        double xy[2], t1, t2;
        xy[0] = uniform(-0.05, 0.25);
        xy[1] = uniform(0.15, 0.42);
        fb_inverse_kinematics(m, xy, NULL, th);
        fb_singularity_measures(m, th, &t1, &t2);
        if (t1 > 0.15 && t2 > 0.15) return;
    }
}

#endif
