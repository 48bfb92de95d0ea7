/* Fuzz target of the gain-file and plant-file loaders (libFuzzer entry point; also driven by
 * random_driver.c where libFuzzer is not available).
 *
 * Inputs whose first byte is odd get their [checksum] sha256 recomputed before parsing, so that
 * mutations also reach the checks behind the checksum (NaN, gains, stability, limits, ranges).
 * Invariants checked on every input: the loader returns a known code, fills err consistently,
 * and an accepted file is finite and passes validation again. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fivebar/fivebar.h"

#define REQUIRE(cond)                                                                          \
    do {                                                                                       \
        if (!(cond)) abort();                                                                  \
    } while (0)

static void fix_checksum(char *text, size_t size)
{
    static const char key[] = "\n[checksum]";
    static const char sha[] = "sha256 = \"";
    size_t i, body = 0, at = 0;
    int found = 0;
    char hex[65];
    for (i = 0; i + sizeof key - 1 <= size; ++i)
        if (memcmp(text + i, key, sizeof key - 1) == 0) {
            body = i + 1;
            found = 1;
            break;
        }
    if (!found) return;
    found = 0;
    for (i = body; i + sizeof sha - 1 + 64 <= size; ++i)
        if (memcmp(text + i, sha, sizeof sha - 1) == 0) {
            at = i + sizeof sha - 1;
            found = 1;
            break;
        }
    if (!found) return;
    fb_sha256_hex(text, body, hex);
    memcpy(text + at, hex, 64);
}

static void check_error(fb_status st, const fb_error *err)
{
    REQUIRE(st >= FB_OK && st < FB_ERR_COUNT_);
    REQUIRE(err->code == st);
    REQUIRE(memchr(err->message, '\0', sizeof err->message) != NULL);
    REQUIRE(st == FB_OK ? err->message[0] == '\0' : err->message[0] != '\0');
    REQUIRE(strchr(err->message, '\n') == NULL);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    /* an exact-size heap copy, so that AddressSanitizer sees any read past the end */
    char *text = (char *)malloc(size ? size : 1);
    fb_gain_file gf;
    fb_plant_file pf;
    fb_error err;
    fb_status st;
    if (!text) return 0;
    if (size) memcpy(text, data, size);
    if (size && (data[0] & 1)) fix_checksum(text, size);

    memset(&err, 0x5a, sizeof err);
    st = fb_parse_gain_file(text, size, &gf, &err);
    check_error(st, &err);
    if (st == FB_OK) {
        fb_error again;
        REQUIRE(fb_validate_gain_file(&gf, &again) == FB_OK);
        REQUIRE(gf.gains.kv[0] * gf.gains.kp[0] > gf.gains.ki[0]);
        REQUIRE(gf.model.act.torque_limit[0] <= FB_RATED_TORQUE_NM * (1.0 + FB_RATING_TOLERANCE));
    }
    memset(&err, 0x5a, sizeof err);
    st = fb_parse_plant_file(text, size, &pf, &err);
    check_error(st, &err);
    free(text);
    return 0;
}
