/* Strict loader of the gain file (schema "fivebar-gains/1") and the plant file
 * (schema "fivebar-plant/1"). Format: the TOML subset that fivebar_jax.export writes:
 *
 *   schema = "fivebar-gains/1"          first key of the file
 *   [section]                           known sections only, each once
 *   key = value   # comment             value: "string", true/false, number, [n, n, ...]
 *   ...
 *   [checksum]                          last section
 *   sha256 = "<64 hex>"                 SHA-256 of every byte before the "[checksum]" line
 *
 * Numbers are TOML decimal integers/floats (no underscores, no hex); inf and nan parse but are
 * refused as non-finite. Every refusal has its own fb_status code and a one-line message.
 * Parsing works in place on the caller's text: no allocation. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <complex.h>
#include <fcntl.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "fivebar/fivebar.h"

#define MAX_ARRAY 8
#define MAX_SECTIONS 16
#define MAX_KEYS 128

const char *fb_status_name(fb_status code)
{
    return (code >= 0 && code < FB_ERR_COUNT_) ? FB_STATUS_NAMES[code] : "FB_ERR_UNKNOWN";
}

const char *fb_status_summary(fb_status code)
{
    return (code >= 0 && code < FB_ERR_COUNT_) ? FB_STATUS_SUMMARIES[code] : "unknown error";
}

static fb_status fail(fb_error *err, fb_status code, int line, const char *fmt, ...)
{
    va_list ap;
    char detail[200];
    va_start(ap, fmt);
    vsnprintf(detail, sizeof detail, fmt, ap);
    va_end(ap);
    if (err) {
        err->code = code;
        err->line = line;
        if (line > 0)
            snprintf(err->message, sizeof err->message, "line %d: %s: %s", line,
                     FB_STATUS_SUMMARIES[code], detail);
        else
            snprintf(err->message, sizeof err->message, "%s: %s", FB_STATUS_SUMMARIES[code], detail);
    }
    return code;
}

static void ok(fb_error *err)
{
    if (err) {
        err->code = FB_OK;
        err->line = 0;
        err->message[0] = '\0';
    }
}

/* ---- lexing ------------------------------------------------------------------------------ */

typedef struct {
    const char *p;   /* cursor */
    const char *end; /* end of the line (excluding the newline) */
} cursor;

static int is_name_char(char c)
{
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_';
}

static void skip_ws(cursor *c)
{
    while (c->p < c->end && (*c->p == ' ' || *c->p == '\t')) c->p++;
}

/* After a value or a section header: whitespace, then an optional comment, then the end. */
static int at_line_end(cursor *c)
{
    skip_ws(c);
    return c->p == c->end || *c->p == '#';
}

static size_t read_name(cursor *c, char *out, size_t cap)
{
    size_t n = 0;
    while (c->p < c->end && is_name_char(*c->p)) {
        if (n + 1 < cap) out[n] = *c->p;
        n++;
        c->p++;
    }
    out[n < cap ? n : cap - 1] = '\0';
    return n;
}

typedef enum { NUM_BAD, NUM_INT, NUM_FLOAT, NUM_NONFINITE } num_class;

/* TOML decimal number grammar (no underscores); returns its class and the token length. */
static num_class scan_number(const char *s, const char *end, size_t *len)
{
    const char *p = s;
    int is_float = 0;
    if (p < end && (*p == '+' || *p == '-')) p++;
    if (end - p >= 3 && (strncmp(p, "inf", 3) == 0 || strncmp(p, "nan", 3) == 0)) {
        p += 3;
        *len = (size_t)(p - s);
        return NUM_NONFINITE;
    }
    if (p >= end || *p < '0' || *p > '9') return NUM_BAD;
    if (*p == '0') {
        p++;
    } else {
        while (p < end && *p >= '0' && *p <= '9') p++;
    }
    if (p < end && *p == '.') {
        p++;
        if (p >= end || *p < '0' || *p > '9') return NUM_BAD;
        while (p < end && *p >= '0' && *p <= '9') p++;
        is_float = 1;
    }
    if (p < end && (*p == 'e' || *p == 'E')) {
        p++;
        if (p < end && (*p == '+' || *p == '-')) p++;
        if (p >= end || *p < '0' || *p > '9') return NUM_BAD;
        while (p < end && *p >= '0' && *p <= '9') p++;
        is_float = 1;
    }
    *len = (size_t)(p - s);
    return is_float ? NUM_FLOAT : NUM_INT;
}

typedef enum { V_STR, V_BOOL, V_NUM, V_ARRAY } value_type;

typedef struct {
    value_type type;
    int count;                  /* numbers in the array (1 for a scalar number) */
    double num[MAX_ARRAY];
    long integer[MAX_ARRAY];
    num_class cls[MAX_ARRAY];
    int boolean;
    const char *str;
    size_t str_len;
} value;

/* One number at c->p. Returns 0 on a syntax error. */
static int parse_number(cursor *c, value *v, int index)
{
    size_t len = 0;
    char buf[64];
    num_class cls = scan_number(c->p, c->end, &len);
    if (cls == NUM_BAD || len >= sizeof buf) return 0;
    /* the token must end at a delimiter */
    if (c->p + len < c->end) {
        char d = c->p[len];
        if (!(d == ' ' || d == '\t' || d == ',' || d == ']' || d == '#')) return 0;
    }
    memcpy(buf, c->p, len);
    buf[len] = '\0';
    v->cls[index] = cls;
    v->integer[index] = 0;
    if (cls == NUM_NONFINITE) {
        const char *word = buf + (buf[0] == '+' || buf[0] == '-');
        double x = word[0] == 'n' ? NAN : INFINITY;
        v->num[index] = buf[0] == '-' ? -x : x;
    } else {
        errno = 0;
        v->num[index] = strtod(buf, NULL);
        if (errno == ERANGE && fabs(v->num[index]) > 1.0) v->cls[index] = NUM_NONFINITE;
        if (cls == NUM_INT) {
            errno = 0;
            v->integer[index] = strtol(buf, NULL, 10);
            if (errno == ERANGE || v->integer[index] > 2147483647L
                || v->integer[index] < -2147483647L)
                v->cls[index] = NUM_FLOAT; /* too large for an integer key */
        }
    }
    c->p += len;
    return 1;
}

/* Returns FB_OK, FB_ERR_SYNTAX or FB_ERR_TYPE (a string inside an array, or too many items). */
static fb_status parse_value(cursor *c, value *v)
{
    memset(v, 0, sizeof *v);
    if (c->p >= c->end) return FB_ERR_SYNTAX;
    if (*c->p == '"') {
        const char *q = ++c->p;
        while (q < c->end && *q != '"' && *q != '\\') q++;
        if (q >= c->end || *q != '"') return FB_ERR_SYNTAX; /* unterminated or an escape */
        v->type = V_STR;
        v->str = c->p;
        v->str_len = (size_t)(q - c->p);
        c->p = q + 1;
        return FB_OK;
    }
    if (*c->p == '[') {
        c->p++;
        v->type = V_ARRAY;
        skip_ws(c);
        if (c->p < c->end && *c->p == ']') {
            c->p++;
            return FB_OK;
        }
        for (;;) {
            skip_ws(c);
            if (c->p >= c->end) return FB_ERR_SYNTAX;
            if (*c->p == ']' && v->count > 0) { /* after a trailing comma */
                c->p++;
                return FB_OK;
            }
            if (*c->p == '"' || *c->p == '[' || *c->p == 't' || *c->p == 'f') {
                /* valid TOML, but outside the subset: arrays hold numbers only */
                return FB_ERR_TYPE;
            }
            if (v->count >= MAX_ARRAY) return FB_ERR_TYPE;
            if (!parse_number(c, v, v->count)) return FB_ERR_SYNTAX;
            v->count++;
            skip_ws(c);
            if (c->p < c->end && *c->p == ',') {
                c->p++;
                continue;
            }
            if (c->p < c->end && *c->p == ']') {
                c->p++;
                return FB_OK;
            }
            return FB_ERR_SYNTAX;
        }
    }
    if ((size_t)(c->end - c->p) >= 4 && strncmp(c->p, "true", 4) == 0
        && (c->p + 4 == c->end || !is_name_char(c->p[4]))) {
        v->type = V_BOOL;
        v->boolean = 1;
        c->p += 4;
        return FB_OK;
    }
    if ((size_t)(c->end - c->p) >= 5 && strncmp(c->p, "false", 5) == 0
        && (c->p + 5 == c->end || !is_name_char(c->p[5]))) {
        v->type = V_BOOL;
        v->boolean = 0;
        c->p += 5;
        return FB_OK;
    }
    v->type = V_NUM;
    v->count = 1;
    return parse_number(c, v, 0) ? FB_OK : FB_ERR_SYNTAX;
}

static const char *value_type_name(const value *v)
{
    switch (v->type) {
    case V_STR: return "a string";
    case V_BOOL: return "a boolean";
    case V_NUM: return "a number";
    case V_ARRAY: return "an array";
    }
    return "?";
}

static const char *expected_name(const fb_key_spec *k)
{
    switch (k->kind) {
    case FB_KIND_F64: return k->count ? "an array of numbers" : "a number";
    case FB_KIND_I32: return k->count ? "an array of integers" : "an integer";
    case FB_KIND_BOOL: return "true or false";
    case FB_KIND_STR: return "a string";
    }
    return "?";
}

/* Store v into the field of key k; FB_ERR_TYPE if it does not fit. */
static fb_status store(const fb_key_spec *k, const value *v, char *base, fb_error *err, int line)
{
    char *field = base + k->offset;
    int i;
    switch (k->kind) {
    case FB_KIND_STR:
        if (v->type != V_STR) break;
        if (v->str_len >= FB_STR_MAX)
            return fail(err, FB_ERR_TYPE, line, "%s.%s: string longer than %d characters",
                        k->section, k->key, FB_STR_MAX - 1);
        memcpy(field, v->str, v->str_len);
        field[v->str_len] = '\0';
        return FB_OK;
    case FB_KIND_BOOL:
        if (v->type != V_BOOL) break;
        *(int *)(void *)field = v->boolean;
        return FB_OK;
    case FB_KIND_F64:
    case FB_KIND_I32: {
        int want = k->count ? k->count : 1;
        if (k->count ? v->type != V_ARRAY : v->type != V_NUM) break;
        if (v->count != want)
            return fail(err, FB_ERR_TYPE, line, "%s.%s: expected %d numbers, got %d", k->section,
                        k->key, want, v->count);
        for (i = 0; i < want; ++i) {
            if (k->kind == FB_KIND_F64) {
                ((double *)(void *)field)[i] = v->num[i];
            } else {
                if (v->cls[i] != NUM_INT)
                    return fail(err, FB_ERR_TYPE, line, "%s.%s: expected integers", k->section,
                                k->key);
                ((int *)(void *)field)[i] = (int)v->integer[i];
            }
        }
        return FB_OK;
    }
    }
    return fail(err, FB_ERR_TYPE, line, "%s.%s: expected %s, got %s", k->section, k->key,
                expected_name(k), value_type_name(v));
}

static int is_hex64(const char *s, size_t n)
{
    size_t i;
    if (n != 64) return 0;
    for (i = 0; i < n; ++i)
        if (!((s[i] >= '0' && s[i] <= '9') || (s[i] >= 'a' && s[i] <= 'f'))) return 0;
    return 1;
}

/* ---- the parser ------------------------------------------------------------------------- */

static fb_status parse(const fb_file_format *fmt, const char *text, size_t length, char *base,
                       fb_error *err)
{
    unsigned char seen_key[MAX_KEYS];
    unsigned char seen_section[MAX_SECTIONS];
    const char *pos = text, *stop = text + length;
    int line = 0, have_schema = 0, section = -1, checksum_section = -1;
    size_t body_length = 0, i;
    char sha_given[65] = {0};
    int have_sha = 0;

    memset(seen_key, 0, sizeof seen_key);
    memset(seen_section, 0, sizeof seen_section);
    for (i = 0; i < fmt->n_sections; ++i)
        if (strcmp(fmt->sections[i], "checksum") == 0) checksum_section = (int)i;

    /* the whole text must be printable ASCII, tab, and newlines (CR only before LF) */
    for (i = 0; i < length; ++i) {
        unsigned char ch = (unsigned char)text[i];
        if (ch == '\n' || ch == '\t' || (ch >= 0x20 && ch < 0x7f)) continue;
        if (ch == '\r' && i + 1 < length && text[i + 1] == '\n') continue;
        {
            int ln = 1;
            size_t j;
            for (j = 0; j < i; ++j) ln += text[j] == '\n';
            return fail(err, FB_ERR_ENCODING, ln, "byte 0x%02x at offset %lu", ch,
                        (unsigned long)i);
        }
    }

    while (pos < stop) {
        const char *nl = memchr(pos, '\n', (size_t)(stop - pos));
        const char *line_start = pos;
        cursor c;
        char name[48];
        size_t name_len;
        c.p = pos;
        c.end = nl ? nl : stop;
        if (c.end > c.p && c.end[-1] == '\r') c.end--;
        pos = nl ? nl + 1 : stop;
        line++;

        skip_ws(&c);
        if (c.p == c.end || *c.p == '#') continue;

        if (*c.p == '[') {
            int found = -1;
            c.p++;
            name_len = read_name(&c, name, sizeof name);
            if (name_len == 0 || c.p >= c.end || *c.p != ']')
                return fail(err, FB_ERR_SYNTAX, line, "malformed section header");
            c.p++;
            if (!at_line_end(&c))
                return fail(err, FB_ERR_SYNTAX, line, "text after the section header");
            if (!have_schema)
                return fail(err, FB_ERR_SCHEMA, line,
                            "the file must start with schema = \"%s\"", fmt->schema);
            if (section == checksum_section)
                return fail(err, FB_ERR_CHECKSUM, line,
                            "[checksum] must be the last section (found [%.40s] after it)", name);
            for (i = 0; i < fmt->n_sections; ++i)
                if (name_len < sizeof name && strcmp(fmt->sections[i], name) == 0) found = (int)i;
            if (found < 0)
                return fail(err, FB_ERR_UNKNOWN_SECTION, line, "[%.40s]", name);
            if (seen_section[found])
                return fail(err, FB_ERR_DUPLICATE_KEY, line, "section [%s] given twice", name);
            seen_section[found] = 1;
            section = found;
            if (found == checksum_section) body_length = (size_t)(line_start - text);
            continue;
        }

        name_len = read_name(&c, name, sizeof name);
        if (name_len == 0)
            return fail(err, FB_ERR_SYNTAX, line, "expected [section], key = value or # comment");
        if (name_len >= sizeof name)
            return fail(err, FB_ERR_UNKNOWN_KEY, line, "key of %lu characters",
                        (unsigned long)name_len);
        skip_ws(&c);
        if (c.p >= c.end || *c.p != '=')
            return fail(err, FB_ERR_SYNTAX, line, "expected '=' after '%s'", name);
        c.p++;
        skip_ws(&c);
        {
            value v;
            fb_status st = parse_value(&c, &v);
            if (st == FB_ERR_SYNTAX)
                return fail(err, FB_ERR_SYNTAX, line, "malformed value of '%s'", name);
            if (st == FB_OK && !at_line_end(&c))
                return fail(err, FB_ERR_SYNTAX, line, "text after the value of '%s'", name);

            if (!have_schema) {
                /* the first key of the file */
                if (section != -1 || strcmp(name, "schema") != 0)
                    return fail(err, FB_ERR_SCHEMA, line,
                                "the file must start with schema = \"%s\"", fmt->schema);
                if (st != FB_OK || v.type != V_STR || v.str_len != strlen(fmt->schema)
                    || strncmp(v.str, fmt->schema, v.str_len) != 0)
                    return fail(err, FB_ERR_SCHEMA, line, "expected schema = \"%s\"",
                                fmt->schema);
                have_schema = 1;
                continue;
            }
            if (section == -1) {
                if (strcmp(name, "schema") == 0)
                    return fail(err, FB_ERR_DUPLICATE_KEY, line, "schema given twice");
                return fail(err, FB_ERR_UNKNOWN_KEY, line, "'%s' at the top level", name);
            }
            if (section == checksum_section) {
                if (strcmp(name, "sha256") != 0)
                    return fail(err, FB_ERR_UNKNOWN_KEY, line, "'%s' in [checksum]", name);
                if (have_sha)
                    return fail(err, FB_ERR_DUPLICATE_KEY, line, "checksum.sha256 given twice");
                if (st != FB_OK || v.type != V_STR || !is_hex64(v.str, v.str_len))
                    return fail(err, FB_ERR_CHECKSUM, line,
                                "checksum.sha256 must be 64 lowercase hex digits");
                memcpy(sha_given, v.str, 64);
                have_sha = 1;
                continue;
            }
            {
                int found = -1;
                for (i = 0; i < fmt->n_keys; ++i)
                    if (strcmp(fmt->keys[i].section, fmt->sections[section]) == 0
                        && strcmp(fmt->keys[i].key, name) == 0)
                        found = (int)i;
                if (found < 0)
                    return fail(err, FB_ERR_UNKNOWN_KEY, line, "'%s' in [%s]", name,
                                fmt->sections[section]);
                if (seen_key[found])
                    return fail(err, FB_ERR_DUPLICATE_KEY, line, "%s.%s given twice",
                                fmt->sections[section], name);
                if (st == FB_ERR_TYPE)
                    return fail(err, FB_ERR_TYPE, line, "%s.%s: expected %s",
                                fmt->sections[section], name, expected_name(&fmt->keys[found]));
                st = store(&fmt->keys[found], &v, base, err, line);
                if (st != FB_OK) return st;
                seen_key[found] = 1;
            }
        }
    }

    if (!have_schema)
        return fail(err, FB_ERR_SCHEMA, 0, "no schema = \"%s\" (empty file?)", fmt->schema);
    for (i = 0; i < fmt->n_keys; ++i) {
        const fb_key_spec *k = &fmt->keys[i];
        if (seen_key[i]) continue;
        if (!k->optional)
            return fail(err, FB_ERR_MISSING_KEY, 0, "%s.%s", k->section, k->key);
        { /* an absent optional key reads as its default (float keys only) */
            int j;
            for (j = 0; j < (k->count ? k->count : 1); ++j)
                ((double *)(void *)(base + k->offset))[j] = k->default_value[j];
        }
    }
    if (checksum_section < 0 || !seen_section[checksum_section] || !have_sha)
        return fail(err, FB_ERR_CHECKSUM, 0, "no [checksum] sha256 at the end of the file");
    {
        char actual[65];
        fb_sha256_hex(text, body_length, actual);
        if (memcmp(actual, sha_given, 64) != 0)
            return fail(err, FB_ERR_CHECKSUM, 0,
                        "sha256 of the file is %.12s..., the file says %.12s... (edited?)",
                        actual, sha_given);
    }
    return FB_OK;
}

/* ---- the meaning: the rules of fivebar_jax/spec/layout.py, in the order of each format ---- */

typedef struct {
    const char *base;        /* the file struct the format's offsets point into */
    const fb_gain_file *gf;  /* the gain file's rules only */
    const fb_model *model;   /* the geometry rule */
} rule_input;

static const double *f64_at(const char *base, const fb_key_spec *k)
{
    return (const double *)(const void *)(base + k->offset);
}

static fb_status rule_finite(const fb_file_format *fmt, const char *base, fb_error *err)
{
    size_t i;
    int j;
    for (i = 0; i < fmt->n_keys; ++i) {
        const fb_key_spec *k = &fmt->keys[i];
        const double *x = f64_at(base, k);
        if (k->kind != FB_KIND_F64) continue;
        for (j = 0; j < (k->count ? k->count : 1); ++j)
            if (!isfinite(x[j]))
                return fail(err, FB_ERR_NONFINITE, 0, "%s.%s[%d] is %g", k->section, k->key, j,
                            x[j]);
    }
    return FB_OK;
}

static int is_name(const char *s)
{
    size_t i, n = strlen(s);
    if (n == 0) return 0;
    for (i = 0; i < n; ++i)
        if (!(is_name_char(s[i]) || s[i] == '.' || s[i] == '-')) return 0;
    return 1;
}

static fb_status rule_ranges(const fb_file_format *fmt, const char *base, fb_error *err)
{
    size_t i;
    int j, a;
    for (i = 0; i < fmt->n_keys; ++i) {
        const fb_key_spec *k = &fmt->keys[i];
        if (k->kind == FB_KIND_STR) {
            const char *s = base + k->offset;
            if (k->form == FB_FORM_NAME && !is_name(s))
                return fail(err, FB_ERR_INVALID_VALUE, 0,
                            "%s.%s = \"%.40s\": must be 1 to %d of A-Z a-z 0-9 _ . -", k->section,
                            k->key, s, FB_STR_MAX - 1);
            if (k->form == FB_FORM_HEX64 && !is_hex64(s, strlen(s)))
                return fail(err, FB_ERR_INVALID_VALUE, 0,
                            "%s.%s: must be 64 lowercase hex digits", k->section, k->key);
            continue;
        }
        if (!k->has_range) continue;
        for (j = 0; j < (k->count ? k->count : 1); ++j) {
            double x = k->kind == FB_KIND_F64 ? f64_at(base, k)[j]
                                              : (double)((const int *)(const void *)(base + k->offset))[j];
            int inside = 0;
            if (k->n_allowed) {
                for (a = 0; a < k->n_allowed; ++a) inside |= x == k->allowed[a];
                if (!inside)
                    return fail(err, FB_ERR_INVALID_VALUE, 0, "%s.%s[%d] = %.17g: must be one of "
                                "%g%s%g", k->section, k->key, j, x, k->allowed[0],
                                k->n_allowed > 1 ? ", " : "", k->allowed[k->n_allowed > 1]);
            } else if (!(x >= k->lo && x <= k->hi)) {
                return fail(err, FB_ERR_INVALID_VALUE, 0, "%s.%s[%d] = %.17g: outside [%g, %g] %s",
                            k->section, k->key, j, x, k->lo, k->hi, k->unit);
            }
        }
    }
    return FB_OK;
}

static fb_status rule_geometry(const fb_model *m, fb_error *err)
{
    if (m->lengths[0] > m->lengths[1] + m->lengths[2] + m->lengths[3] + m->lengths[4])
        return fail(err, FB_ERR_INVALID_VALUE, 0,
                    "model.lengths: base L1 = %g longer than the other links together",
                    m->lengths[0]);
    return FB_OK;
}

static fb_status rule_gain_signs(const fb_gains *g, fb_error *err)
{
    int j;
    for (j = 0; j < 2; ++j) {
        if (!(g->kp[j] > 0))
            return fail(err, FB_ERR_NONPOSITIVE_GAIN, 0, "gains.kp[%d] = %g must be > 0", j,
                        g->kp[j]);
        if (!(g->kv[j] > 0))
            return fail(err, FB_ERR_NONPOSITIVE_GAIN, 0, "gains.kv[%d] = %g must be > 0", j,
                        g->kv[j]);
        if (!(g->ki[j] >= 0))
            return fail(err, FB_ERR_NONPOSITIVE_GAIN, 0, "gains.ki[%d] = %g must be >= 0", j,
                        g->ki[j]);
    }
    return FB_OK;
}

static fb_status rule_continuous_stability(const fb_gains *g, fb_error *err)
{
    int j;
    for (j = 0; j < 2; ++j)
        if (!(g->kv[j] * g->kp[j] > g->ki[j]))
            return fail(err, FB_ERR_UNSTABLE_GAINS, 0,
                        "joint %d: kv*kp = %g <= ki = %g (s^3 + kv s^2 + kp s + ki is not "
                        "Hurwitz)", j == 0 ? 2 : 5, g->kv[j] * g->kp[j], g->ki[j]);
    return FB_OK;
}

static fb_status rule_rating(const fb_gain_file *gf, fb_error *err)
{
    int j;
    for (j = 0; j < 2; ++j) {
        if (gf->model.act.torque_limit[j] > FB_RATED_TORQUE_NM * (1.0 + FB_RATING_TOLERANCE))
            return fail(err, FB_ERR_LIMIT_EXCEEDS_ACTUATOR, 0,
                        "actuators.torque_limit[%d] = %g N m > rated %g N m", j,
                        gf->model.act.torque_limit[j], FB_RATED_TORQUE_NM);
        if (gf->limits.max_velocity[j] > FB_RATED_VELOCITY_RAD_S * (1.0 + FB_RATING_TOLERANCE))
            return fail(err, FB_ERR_LIMIT_EXCEEDS_ACTUATOR, 0,
                        "limits.max_velocity[%d] = %g rad/s > rated %g rad/s", j,
                        gf->limits.max_velocity[j], FB_RATED_VELOCITY_RAD_S);
    }
    return FB_OK;
}

/* ---- the sampled-data rule -------------------------------------------------------------- */

#define POLY_MAX 8 /* coefficients, lowest power first */

static void poly_mul(const double *a, int na, const double *b, int nb, double *out, int *nout)
{
    double r[POLY_MAX * 2];
    int i, j;
    for (i = 0; i < na + nb - 1; ++i) r[i] = 0.0;
    for (i = 0; i < na; ++i)
        for (j = 0; j < nb; ++j) r[i + j] += a[i] * b[j];
    *nout = na + nb - 1;
    for (i = 0; i < *nout; ++i) out[i] = r[i];
}

static void poly_add(double *acc, int *nacc, const double *b, int nb, double scale)
{
    int i;
    for (i = *nacc; i < nb; ++i) acc[i] = 0.0;
    if (nb > *nacc) *nacc = nb;
    for (i = 0; i < nb; ++i) acc[i] += scale * b[i];
}

/* The roots z[0 .. n-1] of the polynomial c (highest power first, n_coeffs <= POLY_MAX * 2)
 * by the Aberth-Ehrlich iteration; returns n (roots at 0 left out), -1 when the iteration
 * diverges. Not the Schur-Cohn recursion: its reflection coefficients lose the digits that
 * decide roots within 1e-5 of the unit circle, where a high control rate puts the slow poles;
 * the roots themselves are determined to ~1e-10 there. */
static int poly_roots(const double *c_in, int n_coeffs, double complex *z)
{
    double c[POLY_MAX * 2];
    double bound = 0.0;
    int n = n_coeffs - 1, i, k, iter;
    while (n > 0 && c_in[0] == 0.0) { /* a vanishing leading coefficient: lower degree */
        c_in++;
        n--;
    }
    for (i = 0; i <= n; ++i) c[i] = c_in[i] / c_in[0];
    while (n > 0 && c[n] == 0.0) n--; /* roots at 0 */
    if (n == 0) return 0;
    for (i = 1; i <= n; ++i) /* Cauchy: every root within 1 + max |c_i| */
        if (fabs(c[i]) > bound) bound = fabs(c[i]);
    for (k = 0; k < n; ++k)
        z[k] = (1.0 + bound) * cexp(I * (2.0 * FB_PI * k / n + 0.4));
    for (iter = 0; iter < 1000; ++iter) {
        double worst = 0.0;
        for (k = 0; k < n; ++k) {
            double complex p = c[0], dp = 0.0, sum = 0.0, ratio, step;
            for (i = 1; i <= n; ++i) {
                dp = dp * z[k] + p;
                p = p * z[k] + c[i];
            }
            if (p == 0.0) continue;
            for (i = 0; i < n; ++i)
                if (i != k) sum += 1.0 / (z[k] - z[i]);
            ratio = p / dp;
            step = ratio / (1.0 - ratio * sum);
            if (!isfinite(creal(step)) || !isfinite(cimag(step))) return -1;
            z[k] -= step;
            if (cabs(step) > worst * (1.0 + cabs(z[k]))) worst = cabs(step) / (1.0 + cabs(z[k]));
        }
        if (worst < 1e-17) break;
    }
    return n;
}

/* Largest |root| of the polynomial c (highest power first); inf when the iteration diverges. */
static double max_root_modulus(const double *c, int n_coeffs)
{
    double complex z[POLY_MAX * 2];
    double rho = 0.0;
    int n = poly_roots(c, n_coeffs, z), k;
    if (n < 0) return INFINITY;
    for (k = 0; k < n; ++k)
        if (cabs(z[k]) > rho) rho = cabs(z[k]);
    return rho;
}

int fb_joint_sampled_data_stable(double kp, double kv, double ki, double dt, double filter_a,
                                 int delay_ticks, double radius)
{
    /* stability.characteristic_polynomial: 2 z^d (z-1)^3 (z-a) + dt (z+1) [kp dt (z-a)(z-1) +
     * kv (1-a)(z-1)^2 + ki dt^2 z (z-a)]; with ki = 0 both terms share (z-1), divided out:
     * 2 z^d (z-1)^2 (z-a) + dt (z+1) [kp dt (z-a) + kv (1-a)(z-1)] */
    const double a = filter_a, zm1[2] = {-1.0, 1.0}, zma[2] = {-a, 1.0}, zp1[2] = {1.0, 1.0};
    const double z[2] = {0.0, 1.0};
    double lhs[POLY_MAX * 2] = {2.0}, fb[POLY_MAX * 2], t[POLY_MAX * 2], hi_first[POLY_MAX * 2];
    int nl = 1, nf = 0, nt, i, powers = ki == 0.0 ? 2 : 3;
    for (i = 0; i < delay_ticks; ++i) poly_mul(lhs, nl, z, 2, lhs, &nl);
    for (i = 0; i < powers; ++i) poly_mul(lhs, nl, zm1, 2, lhs, &nl);
    poly_mul(lhs, nl, zma, 2, lhs, &nl);
    if (ki == 0.0) {
        double k1[2] = {kp * dt * -a, kp * dt}, k2[2] = {kv * (1.0 - a) * -1.0, kv * (1.0 - a)};
        nf = 0;
        poly_add(fb, &nf, k1, 2, 1.0);
        poly_add(fb, &nf, k2, 2, 1.0);
    } else {
        poly_mul(zma, 2, zm1, 2, t, &nt);
        nf = 0;
        poly_add(fb, &nf, t, nt, kp * dt);
        poly_mul(zm1, 2, zm1, 2, t, &nt);
        poly_add(fb, &nf, t, nt, kv * (1.0 - a));
        poly_mul(z, 2, zma, 2, t, &nt);
        poly_add(fb, &nf, t, nt, ki * dt * dt);
    }
    poly_mul(zp1, 2, fb, nf, t, &nt);
    poly_add(lhs, &nl, t, nt, dt);
    for (i = 0; i < nl; ++i) hi_first[i] = lhs[nl - 1 - i];
    /* stability.joints_stable: spectral radius <= exp(-min_decay_rate dt) */
    return max_root_modulus(hi_first, nl) <= radius;
}

/* stability._step_through_lag: T^2 phi3(h/T) = h^2/2 - T h + T^2 (1 - e^{-h/T}), the double
 * integrator's response to a unit step through the current loop (T = 0: h^2/2) */
static double step_through_lag(double h, double tc)
{
    double x;
    if (tc <= 0.0) return 0.5 * h * h;
    x = h / tc;
    if (x < 0.5) { /* phi3(x) = x^3/3! - x^4/4! + ...: the closed form cancels here */
        double term = x * x * x / 6.0, total = 0.0;
        int k = 3;
        while (fabs(term) > 1e-18 * fabs(total) || k < 6) {
            total += term;
            k++;
            term *= -x / k;
        }
        return tc * tc * total;
    }
    return 0.5 * h * h - tc * h - tc * tc * expm1(-x);
}

int fb_joint_drive_stable(double kp, double kv, double ki, double dt, double filter_a,
                          int delay_ticks, double latency_fraction, double current_time_constant,
                          double min_decay_rate)
{
    /* stability.drive_characteristic_polynomial, in w = z - 1 (lowest power first here):
     * dt z^(d+1) w^P (z-p)(z-a) + N(z) Fb(z), P = 3 (2 with ki = 0, Fb divided by w), and
     * N = (z-p) [dt^2 (1 + w/2) + dt (delta - T) w] + X (1-p) w^2 + T^2 phi3 w^3 */
    const double a = filter_a, tc = current_time_constant;
    const double f = latency_fraction < 0.0 ? 0.0 : (latency_fraction > 1.0 ? 1.0 : latency_fraction);
    const double delta = (1.0 - f) * dt;
    const double one_minus_p = tc > 0.0 ? -expm1(-dt / tc) : 1.0;
    const double x = 0.5 * delta * delta - tc * delta + tc * tc;
    const double w[2] = {0.0, 1.0}, z[2] = {1.0, 1.0}, zma[2] = {1.0 - a, 1.0};
    const double zmp[2] = {one_minus_p, 1.0};
    double inner[2], num[POLY_MAX * 2], lhs[POLY_MAX * 2] = {dt}, fb[POLY_MAX * 2] = {0.0};
    double t[POLY_MAX * 2], hi_first[POLY_MAX * 2], t2phi3, worst = -INFINITY;
    double complex roots[POLY_MAX * 2];
    int nn, nl = 1, nf = 0, nt, i, n;
    if (delay_ticks < 0 || delay_ticks > 1) return 0; /* the layout allows 0 or 1 */
    t2phi3 = step_through_lag(delta, tc);
    inner[0] = dt * dt;
    inner[1] = 0.5 * dt * dt + dt * (delta - tc);
    poly_mul(zmp, 2, inner, 2, num, &nn);
    {
        const double rest[4] = {0.0, 0.0, x * one_minus_p, t2phi3};
        poly_add(num, &nn, rest, 4, 1.0);
    }
    poly_mul(lhs, nl, z, 2, lhs, &nl);
    if (delay_ticks == 1) poly_mul(lhs, nl, z, 2, lhs, &nl);
    poly_mul(lhs, nl, w, 2, lhs, &nl);
    poly_mul(lhs, nl, w, 2, lhs, &nl);
    if (ki > 0.0) poly_mul(lhs, nl, w, 2, lhs, &nl);
    poly_mul(lhs, nl, zmp, 2, lhs, &nl);
    poly_mul(lhs, nl, zma, 2, lhs, &nl);
    if (ki > 0.0) {
        poly_mul(zma, 2, w, 2, t, &nt);
        poly_add(fb, &nf, t, nt, kp * dt);
        poly_mul(w, 2, w, 2, t, &nt);
        poly_add(fb, &nf, t, nt, kv * (1.0 - a));
        poly_mul(z, 2, zma, 2, t, &nt);
        poly_add(fb, &nf, t, nt, ki * dt * dt);
    } else {
        poly_add(fb, &nf, zma, 2, kp * dt);
        poly_add(fb, &nf, w, 2, kv * (1.0 - a));
    }
    poly_mul(num, nn, fb, nf, t, &nt);
    poly_add(lhs, &nl, t, nt, 1.0);
    for (i = 0; i < nl; ++i) {
        if (!isfinite(lhs[i])) return 0;
        hi_first[i] = lhs[nl - 1 - i];
    }
    if (hi_first[nl - 1] == 0.0) return 0; /* a pole at z = 1 */
    n = poly_roots(hi_first, nl, roots);
    if (n < 0) return 0;
    /* |z|^2 - 1 = 2 Re w + |w|^2 against radius^2 - 1 (stability.drive_decay_margin) */
    for (i = 0; i < n; ++i) {
        double m = 2.0 * creal(roots[i]) + creal(roots[i]) * creal(roots[i])
                   + cimag(roots[i]) * cimag(roots[i]);
        if (m > worst) worst = m;
    }
    return worst - expm1(-2.0 * min_decay_rate * dt) <= 0.0;
}

static fb_status rule_drive_latency(const fb_gain_file *gf, fb_error *err)
{
    if (gf->drive.latency * gf->controller.rate_hz > 1.0)
        return fail(err, FB_ERR_INVALID_VALUE, 0,
                    "drive.latency = %g s is more than one period at %g Hz (whole ticks are "
                    "controller.delay_ticks)", gf->drive.latency, gf->controller.rate_hz);
    return FB_OK;
}

static fb_status rule_sampled_data_stability(const fb_gain_file *gf, fb_error *err)
{
    const fb_config *c = &gf->controller;
    const fb_drive *d = &gf->drive;
    double dt = 1.0 / c->rate_hz;
    /* ControllerConfig.filter_coefficient and stability.max_spectral_radius */
    double a = c->velocity_cutoff_hz > 0.0 ? exp(-2.0 * FB_PI * c->velocity_cutoff_hz * dt) : 0.0;
    double radius = exp(-FB_SAMPLED_DATA_MIN_DECAY_RATE * dt);
    int j;
    for (j = 0; j < 2; ++j) {
        const double kp = gf->gains.kp[j], kv = gf->gains.kv[j], ki = gf->gains.ki[j];
        /* stability.joints_stable_with_drive: a joint without latency or current-loop lag is
         * the drive-free rule, to the bit */
        int stable = d->latency == 0.0 && d->current_time_constant[j] == 0.0
                         ? fb_joint_sampled_data_stable(kp, kv, ki, dt, a, c->delay_ticks, radius)
                         : fb_joint_drive_stable(kp, kv, ki, dt, a, c->delay_ticks,
                                                 d->latency / dt, d->current_time_constant[j],
                                                 FB_SAMPLED_DATA_MIN_DECAY_RATE);
        if (!stable)
            return fail(err, FB_ERR_SAMPLED_DATA_UNSTABLE, 0,
                        "joint %d: kp %g, kv %g, ki %g unstable at %g Hz (delay %d, cut-off %g "
                        "Hz, latency %g s, current loop %g s): a discrete pole beyond %.9f",
                        j == 0 ? 2 : 5, kp, kv, ki, c->rate_hz, c->delay_ticks,
                        c->velocity_cutoff_hz, d->latency, d->current_time_constant[j], radius);
    }
    return FB_OK;
}

/* ---- identity --------------------------------------------------------------------------- */

void fb_model_sha256(const fb_model *m, char hex[65])
{
    static fb_plant_file pf; /* the offsets of the table point into a plant file */
    unsigned char buf[MAX_KEYS * MAX_ARRAY * 8];
    size_t i, n = 0;
    int j, b;
    memset(&pf, 0, sizeof pf);
    pf.model = *m;
    for (i = 0; i < FB_PLANT_FORMAT.n_keys; ++i) {
        const fb_key_spec *k = &FB_PLANT_FORMAT.keys[i];
        const char *field = (const char *)&pf + k->offset;
        if (strcmp(k->section, "model") != 0 && strcmp(k->section, "actuators") != 0) continue;
        for (j = 0; j < (k->count ? k->count : 1); ++j) {
            if (k->kind == FB_KIND_F64) {
                uint64_t u;
                memcpy(&u, (const double *)(const void *)field + j, sizeof u);
                for (b = 0; b < 8; ++b) buf[n++] = (unsigned char)(u >> (8 * b));
            } else {
                uint32_t u = (uint32_t)((const int *)(const void *)field)[j];
                for (b = 0; b < 4; ++b) buf[n++] = (unsigned char)(u >> (8 * b));
            }
        }
    }
    fb_sha256_hex(buf, n, hex);
}

static fb_status rule_model_hash(const fb_gain_file *gf, fb_error *err)
{
    char hex[65];
    fb_model_sha256(&gf->model, hex);
    if (strcmp(hex, gf->robot.model_sha256) != 0)
        return fail(err, FB_ERR_MODEL_HASH, 0,
                    "robot.model_sha256 = %.12s..., the model's values hash to %.12s...",
                    gf->robot.model_sha256, hex);
    return FB_OK;
}

static fb_status run_rules(const fb_file_format *fmt, const rule_input *in, fb_error *err)
{
    size_t r;
    for (r = 0; r < fmt->n_rules; ++r) {
        fb_status st = FB_OK;
        const fb_rule rule = fmt->rules[r];
        if (!in->gf && rule != FB_RULE_FINITE && rule != FB_RULE_RANGES
            && rule != FB_RULE_GEOMETRY)
            return fail(err, FB_RULE_CODES[rule], 0, "rule %s needs a gain file",
                        FB_RULE_NAMES[rule]);
        switch (rule) {
        case FB_RULE_FINITE: st = rule_finite(fmt, in->base, err); break;
        case FB_RULE_GAIN_SIGNS: st = rule_gain_signs(&in->gf->gains, err); break;
        case FB_RULE_CONTINUOUS_STABILITY: st = rule_continuous_stability(&in->gf->gains, err); break;
        case FB_RULE_RATING: st = rule_rating(in->gf, err); break;
        case FB_RULE_RANGES: st = rule_ranges(fmt, in->base, err); break;
        case FB_RULE_GEOMETRY: st = rule_geometry(in->model, err); break;
        case FB_RULE_SATURATION_ON:
            if (!in->gf->controller.saturate)
                st = fail(err, FB_ERR_SATURATION_OFF, 0,
                          "controller.saturate = false: torques would exceed torque_limit");
            break;
        case FB_RULE_RATE_MATCHES_TUNING:
            if (in->gf->controller.rate_hz != in->gf->controller.tuned_rate_hz)
                st = fail(err, FB_ERR_RATE_MISMATCH, 0,
                          "controller.rate_hz = %g Hz but the gains were tuned for %g Hz",
                          in->gf->controller.rate_hz, in->gf->controller.tuned_rate_hz);
            break;
        case FB_RULE_DRIVE_LATENCY: st = rule_drive_latency(in->gf, err); break;
        case FB_RULE_SAMPLED_DATA_STABILITY: st = rule_sampled_data_stability(in->gf, err); break;
        case FB_RULE_MODEL_HASH: st = rule_model_hash(in->gf, err); break;
        case FB_RULE_COUNT_: break;
        }
        if (st != FB_OK) return st;
    }
    ok(err);
    return FB_OK;
}

fb_status fb_validate_gain_file(const fb_gain_file *gf, fb_error *err)
{
    rule_input in;
    in.base = (const char *)gf;
    in.gf = gf;
    in.model = &gf->model;
    return run_rules(&FB_GAIN_FORMAT, &in, err);
}

fb_status fb_validate_model(const fb_model *m, fb_error *err)
{
    static fb_plant_file pf;
    rule_input in;
    memset(&pf, 0, sizeof pf);
    pf.model = *m;
    in.base = (const char *)&pf;
    in.gf = NULL;
    in.model = &pf.model;
    return run_rules(&FB_PLANT_FORMAT, &in, err);
}

static fb_status parse_and_check(const fb_file_format *fmt, const char *text, size_t length,
                                 char *out, size_t out_size, const fb_gain_file *gf,
                                 const fb_model *model, fb_error *err)
{
    fb_status st;
    rule_input in;
    memset(out, 0, out_size);
    if (length > FB_GAIN_FILE_MAX_BYTES)
        return fail(err, FB_ERR_TOO_LARGE, 0, "%lu bytes > %d", (unsigned long)length,
                    FB_GAIN_FILE_MAX_BYTES);
    st = parse(fmt, text, length, out, err);
    if (st != FB_OK) return st;
    in.base = out;
    in.gf = gf;
    in.model = model;
    return run_rules(fmt, &in, err);
}

fb_status fb_parse_gain_file(const char *text, size_t length, fb_gain_file *out, fb_error *err)
{
    return parse_and_check(&FB_GAIN_FORMAT, text, length, (char *)out, sizeof *out, out,
                           &out->model, err);
}

fb_status fb_parse_plant_file(const char *text, size_t length, fb_plant_file *out, fb_error *err)
{
    return parse_and_check(&FB_PLANT_FORMAT, text, length, (char *)out, sizeof *out, NULL,
                           &out->model, err);
}

fb_status fb_parse_robot_file(const char *text, size_t length, fb_robot_file *out, fb_error *err)
{
    return parse_and_check(&FB_ROBOT_FORMAT, text, length, (char *)out, sizeof *out, NULL, NULL,
                           err);
}

fb_status fb_check_robot(const fb_gain_file *gf, const fb_robot_file *robot, fb_error *err)
{
    if (strcmp(gf->robot.name, robot->robot.name) != 0)
        return fail(err, FB_ERR_WRONG_ROBOT, 0, "the gain file is for robot '%s', this is '%s'",
                    gf->robot.name, robot->robot.name);
    if (strcmp(gf->robot.model_sha256, robot->robot.model_sha256) != 0)
        return fail(err, FB_ERR_WRONG_ROBOT, 0,
                    "the gain file's model %.12s... is not robot '%s''s model %.12s...",
                    gf->robot.model_sha256, robot->robot.name, robot->robot.model_sha256);
    ok(err);
    return FB_OK;
}

/* Read at most FB_GAIN_FILE_MAX_BYTES + 1 bytes of path into buf. Opened without blocking and
 * refused unless a regular file: a FIFO would block the start-up forever, a directory fails
 * late. */
static fb_status read_file(const char *path, char *buf, size_t *length, fb_error *err)
{
    struct stat sb;
    size_t n = 0;
    int fd = open(path, O_RDONLY | O_NONBLOCK);
    if (fd < 0) return fail(err, FB_ERR_IO, 0, "%s: %s", path, strerror(errno));
    if (fstat(fd, &sb) != 0) {
        int e = errno;
        close(fd);
        return fail(err, FB_ERR_IO, 0, "%s: %s", path, strerror(e));
    }
    if (!S_ISREG(sb.st_mode)) {
        close(fd);
        return fail(err, FB_ERR_NOT_REGULAR_FILE, 0, "%s: %s", path,
                    S_ISDIR(sb.st_mode) ? "a directory" : S_ISFIFO(sb.st_mode) ? "a FIFO"
                                                                               : "not a regular file");
    }
    while (n < FB_GAIN_FILE_MAX_BYTES + 1) {
        ssize_t got = read(fd, buf + n, FB_GAIN_FILE_MAX_BYTES + 1 - n);
        if (got < 0 && errno == EINTR) continue;
        if (got < 0) {
            int e = errno;
            close(fd);
            return fail(err, FB_ERR_IO, 0, "%s: read error (%s)", path, strerror(e));
        }
        if (got == 0) break;
        n += (size_t)got;
    }
    close(fd);
    if (n > FB_GAIN_FILE_MAX_BYTES)
        return fail(err, FB_ERR_TOO_LARGE, 0, "%s: larger than %d bytes", path,
                    FB_GAIN_FILE_MAX_BYTES);
    *length = n;
    return FB_OK;
}

/* The loaders read into a static buffer (not reentrant; they run before the control loop). */
static char file_buffer[FB_GAIN_FILE_MAX_BYTES + 1];

fb_status fb_load_gain_file(const char *path, fb_gain_file *out, fb_error *err)
{
    size_t n = 0;
    fb_status st = read_file(path, file_buffer, &n, err);
    if (st != FB_OK) return st;
    return fb_parse_gain_file(file_buffer, n, out, err);
}

fb_status fb_load_plant_file(const char *path, fb_plant_file *out, fb_error *err)
{
    size_t n = 0;
    fb_status st = read_file(path, file_buffer, &n, err);
    if (st != FB_OK) return st;
    return fb_parse_plant_file(file_buffer, n, out, err);
}

fb_status fb_load_robot_file(const char *path, fb_robot_file *out, fb_error *err)
{
    size_t n = 0;
    fb_status st = read_file(path, file_buffer, &n, err);
    if (st != FB_OK) return st;
    return fb_parse_robot_file(file_buffer, n, out, err);
}
