/* The gain-file loader: the valid file loads; every file of the malformed corpus is refused with
 * the code its manifest (corpus/EXPECTED) names; every truncation and every one-byte edit of the
 * valid file is refused; the error codes are distinct. */
#include <string.h>

#include "check.h"

static long read_all(const char *path, char *buf, long cap)
{
    FILE *f = fopen(path, "rb");
    long n;
    if (!f) return -1;
    n = (long)fread(buf, 1, (size_t)cap, f);
    fclose(f);
    return n;
}

int main(int argc, char **argv)
{
    static char text[FB_GAIN_FILE_MAX_BYTES + 16], big[FB_GAIN_FILE_MAX_BYTES + 16];
    char manifest[4096], line[512];
    fb_gain_file gf;
    fb_plant_file pf;
    fb_robot_file rf;
    fb_error err;
    fb_status st;
    long n, i, refused = 0, files = 0;
    FILE *f;
    int a, b;
    if (argc < 4) return 2;

    st = fb_load_gain_file(argv[1], &gf, &err);
    CHECK(st == FB_OK, "valid gain file: %s", err.message);
    CHECK(gf.controller.rate_hz > 0 && gf.model.lengths[0] > 0, "values read");
    st = fb_load_plant_file(argv[3], &pf, &err);
    CHECK(st == FB_OK, "valid plant file: %s", err.message);
    st = fb_load_plant_file(argv[1], &pf, &err);
    CHECK(st == FB_ERR_SCHEMA, "a gain file is no plant file: %s", fb_status_name(st));

    /* the corpus */
    snprintf(manifest, sizeof manifest, "%s/EXPECTED", argv[2]);
    f = fopen(manifest, "r");
    CHECK(f != NULL, "no manifest %s", manifest);
    while (f && fgets(line, sizeof line, f)) {
        char name[256], code[64], path[4096];
        if (line[0] == '#' || sscanf(line, "%255s %63s", name, code) != 2) continue;
        snprintf(path, sizeof path, "%s/%s", argv[2], name);
        if (strncmp(name, "plant_", 6) == 0)
            st = fb_load_plant_file(path, &pf, &err);
        else if (strncmp(name, "robot_", 6) == 0)
            st = fb_load_robot_file(path, &rf, &err);
        else
            st = fb_load_gain_file(path, &gf, &err);
        CHECK(strcmp(fb_status_name(st), code) == 0, "%s: got %s (%s), expected %s", name,
              fb_status_name(st), err.message, code);
        CHECK(err.code == st && (st == FB_OK || strlen(err.message) > 0), "%s: message", name);
        files++;
    }
    if (f) fclose(f);
    CHECK(files >= 300, "corpus has %ld files", files);
    printf("corpus: %ld files checked\n", files);

    /* truncations and one-byte edits of the valid file */
    n = read_all(argv[1], text, (long)sizeof text);
    CHECK(n > 100, "read %s", argv[1]);
    /* the checksum covers every byte before [checksum]; after the digest only the final
     * newline may go (or turn into a comment) */
    CHECK(text[n - 1] == '\n', "file ends with a newline");
    for (i = 0; i < n - 1; ++i) {
        st = fb_parse_gain_file(text, (size_t)i, &gf, &err);
        CHECK(st != FB_OK, "truncated at %ld accepted", i);
    }
    for (i = 0; i < n - 1; ++i) {
        char saved = text[i];
        text[i] = saved == '#' ? 'x' : '#';
        st = fb_parse_gain_file(text, (size_t)n, &gf, &err);
        refused += st != FB_OK;
        CHECK(st != FB_OK, "edit at %ld accepted", i);
        text[i] = saved;
    }
    printf("%ld of %ld one-byte edits refused\n", refused, n - 1);
    st = fb_parse_gain_file(text, (size_t)n, &gf, &err);
    CHECK(st == FB_OK, "restored text loads");

    memset(big, ' ', sizeof big);
    st = fb_parse_gain_file(big, FB_GAIN_FILE_MAX_BYTES + 1, &gf, &err);
    CHECK(st == FB_ERR_TOO_LARGE, "too large: %s", fb_status_name(st));
    st = fb_load_gain_file(argv[2], &gf, &err); /* the corpus folder */
    CHECK(st == FB_ERR_NOT_REGULAR_FILE, "a directory: %s", fb_status_name(st));
    st = fb_load_gain_file("/nonexistent/gains.toml", &gf, &err);
    CHECK(st == FB_ERR_IO && strstr(err.message, "/nonexistent/gains.toml"), "io: %s", err.message);

    for (a = 0; a < FB_ERR_COUNT_; ++a)
        for (b = a + 1; b < FB_ERR_COUNT_; ++b)
            CHECK(strcmp(fb_status_name((fb_status)a), fb_status_name((fb_status)b)) != 0
                      && strcmp(fb_status_summary((fb_status)a), fb_status_summary((fb_status)b)) != 0,
                  "codes %d and %d share a name", a, b);
    return check_report("test_loader");
}
