/* A self-contained random-mutation fuzzing driver for LLVMFuzzerTestOneInput, for builds without
 * libFuzzer (e.g. gcc). Seeds from the files and folders given, mutates (bit flips, byte edits,
 * dictionary tokens, deletions, line duplication, splicing, truncation) and keeps an input in the
 * pool when it produced a (status, line) pair not seen before: crude feedback, no coverage
 * instrumentation. Build it with FIVEBAR_SANITIZE=ON so that memory errors abort.
 *
 *   fuzz_loader_random [-seconds=N] [-runs=N] [-seed=N] FILE_OR_DIR...
 * Prints "Done N runs in S second(s)" like libFuzzer. */
#define _POSIX_C_SOURCE 200809L
#include <dirent.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "fivebar/fivebar.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define MAX_POOL 4096
#define MAX_INPUT (FB_GAIN_FILE_MAX_BYTES + 64)

typedef struct {
    unsigned char *data;
    size_t size;
} input;

static input pool[MAX_POOL];
static size_t pool_size = 0;
static uint64_t rng_state = 0x9e3779b97f4a7c15ull;

static uint64_t rnd(void)
{
    /* xorshift64* */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return rng_state * 0x2545f4914f6cdd1dull;
}

static void add_input(const unsigned char *d, size_t n)
{
    unsigned char *copy;
    if (pool_size >= MAX_POOL || n > MAX_INPUT) return;
    copy = (unsigned char *)malloc(n ? n : 1);
    if (!copy) return;
    if (n) memcpy(copy, d, n);
    pool[pool_size].data = copy;
    pool[pool_size].size = n;
    pool_size++;
}

static void load_file(const char *path)
{
    FILE *f = fopen(path, "rb");
    unsigned char *buf;
    size_t n;
    if (!f) return;
    buf = (unsigned char *)malloc(MAX_INPUT);
    if (buf) {
        n = fread(buf, 1, MAX_INPUT, f);
        add_input(buf, n);
        free(buf);
    }
    fclose(f);
}

static void load_path(const char *path)
{
    struct stat st;
    if (stat(path, &st) != 0) return;
    if (S_ISDIR(st.st_mode)) {
        DIR *d = opendir(path);
        struct dirent *e;
        if (!d) return;
        while ((e = readdir(d)) != NULL) {
            char full[4096];
            if (e->d_name[0] == '.') continue;
            snprintf(full, sizeof full, "%s/%s", path, e->d_name);
            load_path(full);
        }
        closedir(d);
    } else {
        load_file(path);
    }
}

static const char *const TOKENS[] = {
    "[gains]", "[limits]", "[model]", "[actuators]", "[checksum]", "[controller]",
    "[provenance]", "schema = \"fivebar-gains/1\"\n", "kp = ", "kv = ", "ki = ", " = ", "[",
    "]", ",", "\"", "#", "\n", "\r\n", "nan", "inf", "-inf", "1e309", "-1e309", "0", "-0.0",
    "1e-320", "true", "false", "0.0", "-1", "2147483648", "[1.0, 2.0]", "[1, 2, 3, 4, 5, 6, 7, 8, 9]",
    "sha256 = \"", "torque_limit = [9.0, 9.0]", "\t", "\\", "0x10", "1_000", "+1.5", ".5", "5.",
};

static size_t mutate(unsigned char *d, size_t n, size_t cap)
{
    int rounds = 1 + (int)(rnd() % 4), r;
    for (r = 0; r < rounds; ++r) {
        switch (rnd() % 8) {
        case 0: /* bit flip */
            if (n) d[rnd() % n] ^= (unsigned char)(1u << (rnd() % 8));
            break;
        case 1: /* random byte */
            if (n) d[rnd() % n] = (unsigned char)(rnd() % 256);
            break;
        case 2: /* printable byte */
            if (n) d[rnd() % n] = (unsigned char)(32 + rnd() % 95);
            break;
        case 3: { /* insert a token */
            const char *t = TOKENS[rnd() % (sizeof TOKENS / sizeof TOKENS[0])];
            size_t len = strlen(t), at = n ? rnd() % (n + 1) : 0;
            if (n + len > cap) break;
            memmove(d + at + len, d + at, n - at);
            memcpy(d + at, t, len);
            n += len;
            break;
        }
        case 4: { /* delete a range */
            size_t at, len;
            if (!n) break;
            at = rnd() % n;
            len = 1 + rnd() % 16;
            if (at + len > n) len = n - at;
            memmove(d + at, d + at + len, n - at - len);
            n -= len;
            break;
        }
        case 5: { /* duplicate a line */
            size_t at, end, len;
            if (!n) break;
            at = rnd() % n;
            while (at > 0 && d[at - 1] != '\n') at--;
            end = at;
            while (end < n && d[end] != '\n') end++;
            if (end < n) end++;
            len = end - at;
            if (n + len > cap) break;
            memmove(d + end + len, d + end, n - end);
            memcpy(d + end, d + at, len);
            n += len;
            break;
        }
        case 6: { /* splice with another input */
            const input *o = &pool[rnd() % pool_size];
            size_t at = n ? rnd() % n : 0, from = o->size ? rnd() % o->size : 0;
            size_t len = o->size - from;
            if (at + len > cap) len = cap - at;
            memcpy(d + at, o->data + from, len);
            if (at + len > n) n = at + len;
            break;
        }
        default: /* truncate */
            if (n) n = rnd() % n;
            break;
        }
    }
    return n;
}

int main(int argc, char **argv)
{
    double seconds = 10.0;
    long runs = -1, done = 0;
    unsigned char *buf = (unsigned char *)malloc(2 * MAX_INPUT);
    static unsigned char seen[FB_ERR_COUNT_][512];
    struct timespec t0, t1;
    double elapsed = 0.0;
    int i;
    if (!buf) return 2;
    for (i = 1; i < argc; ++i) {
        if (strncmp(argv[i], "-seconds=", 9) == 0) seconds = atof(argv[i] + 9);
        else if (strncmp(argv[i], "-runs=", 6) == 0) runs = atol(argv[i] + 6);
        else if (strncmp(argv[i], "-seed=", 6) == 0) rng_state = strtoull(argv[i] + 6, NULL, 10) | 1u;
        else load_path(argv[i]);
    }
    if (pool_size == 0) add_input((const unsigned char *)"schema = \"fivebar-gains/1\"\n", 27);
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (;;) {
        const input *src = &pool[rnd() % pool_size];
        size_t n = src->size;
        fb_gain_file gf;
        fb_error err;
        fb_status st;
        if (runs >= 0 && done >= runs) break;
        if ((done & 255) == 0) {
            clock_gettime(CLOCK_MONOTONIC, &t1);
            elapsed = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
            if (runs < 0 && elapsed >= seconds) break;
        }
        memcpy(buf, src->data, n);
        n = mutate(buf, n, 2 * MAX_INPUT);
        LLVMFuzzerTestOneInput(buf, n);
        done++;
        /* feedback: keep inputs that produce a new (status, line) pair */
        st = fb_parse_gain_file((const char *)buf, n, &gf, &err);
        if (st >= 0 && st < FB_ERR_COUNT_) {
            int line = err.line < 0 ? 0 : (err.line > 511 ? 511 : err.line);
            if (!seen[st][line]) {
                seen[st][line] = 1;
                add_input(buf, n);
            }
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    elapsed = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    printf("fuzz_loader_random: pool of %lu inputs\n", (unsigned long)pool_size);
    printf("Done %ld runs in %.0f second(s)\n", done, elapsed);
    for (i = 0; i < (int)pool_size; ++i) free(pool[i].data);
    free(buf);
    return 0;
}
