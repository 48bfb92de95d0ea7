/* Fuzz target of fivebar-rt eval's input: the CSV rows (fb_parse_csv_row) and the torque they
 * are turned into (fb_ctc_torque, fb_saturate), with the gain file FB_FUZZ_GAINS.
 *
 * Invariants on every input: a row is accepted only with exactly 12 finite numbers; the
 * saturated torque of an accepted row is within the torque limit or NaN (a configuration the
 * loop cannot close), never inf. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fivebar/fivebar.h"

#ifndef FB_FUZZ_GAINS
#error "FB_FUZZ_GAINS: the gain file the target evaluates with"
#endif

#define REQUIRE(cond)                                                                          \
    do {                                                                                       \
        if (!(cond)) abort();                                                                  \
    } while (0)

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static fb_gain_file gf;
    static int loaded = 0;
    size_t start = 0, i;
    if (!loaded) {
        fb_error err;
        if (fb_load_gain_file(FB_FUZZ_GAINS, &gf, &err) != FB_OK) {
            fprintf(stderr, "fuzz_eval_csv: %s: %s\n", FB_FUZZ_GAINS, err.message);
            abort();
        }
        loaded = 1;
    }
    for (i = 0; i <= size; ++i) {
        if (i == size || data[i] == '\n') {
            /* an exact-size NUL-terminated heap copy of the line: reads past it are caught */
            size_t n = i - start;
            char *line = (char *)malloc(n + 1);
            double x[12], tau[2], sat[2];
            int column, j;
            fb_csv_status st;
            if (!line) return 0;
            memcpy(line, data + start, n);
            line[n] = '\0';
            if (n && line[n - 1] == '\r') line[n - 1] = '\0';
            st = fb_parse_csv_row(line, x, 12, &column);
            REQUIRE(st >= FB_CSV_OK && st <= FB_CSV_WRONG_COUNT);
            if (st == FB_CSV_OK) {
                for (j = 0; j < 12; ++j) REQUIRE(isfinite(x[j]));
                fb_ctc_torque(&gf.model, &gf.gains, x, x + 2, x + 4, x + 6, x + 8, x + 10, tau);
                fb_saturate(&gf.model, tau, sat);
                for (j = 0; j < 2; ++j)
                    REQUIRE(isnan(sat[j]) || fabs(sat[j]) <= gf.model.act.torque_limit[j]);
            } else {
                REQUIRE(st == FB_CSV_WRONG_COUNT || (column >= 1 && column <= 12));
            }
            free(line);
            start = i + 1;
        }
    }
    return 0;
}
