/* One row of the CSV that fivebar-rt eval/step/model/run --reference read: exactly n
 * comma-separated finite numbers (strtod's decimal or hex floats), nothing after them. No
 * allocation, no I/O. */
#include <math.h>
#include <stdlib.h>

#include "fivebar/fivebar.h"

fb_csv_status fb_parse_csv_row(const char *line, double *x, int n, int *column)
{
    const char *p = line;
    char *end;
    int i;
    *column = 0;
    for (i = 0; i < n; ++i) {
        *column = i + 1;
        x[i] = strtod(p, &end);
        if (end == p) return FB_CSV_NOT_A_NUMBER;
        if (!isfinite(x[i])) return FB_CSV_NONFINITE; /* NaN, inf, or overflow to inf */
        p = end;
        if (i + 1 < n) {
            if (*p != ',') return FB_CSV_WRONG_COUNT;
            p++;
        }
    }
    return *p == '\0' ? FB_CSV_OK : FB_CSV_WRONG_COUNT;
}
