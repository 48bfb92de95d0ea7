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
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fivebar/fivebar.h"

#define GAINS_SCHEMA "fivebar-gains/1"
#define PLANT_SCHEMA "fivebar-plant/1"
#define MAX_ARRAY 8
#define MAX_SECTIONS 8

typedef enum { K_F64, K_I32, K_BOOL, K_STR } value_kind;

typedef struct {
    const char *section;
    const char *key;
    value_kind kind;
    int count;     /* array length; 0 for a scalar */
    size_t offset; /* into fb_gain_file / fb_plant_file */
} key_spec;

#define GF(field) offsetof(fb_gain_file, field)
#define PF(field) offsetof(fb_plant_file, field)

#define PROVENANCE_KEYS(OFF)                                                                   \
    {"provenance", "source_params_sha256", K_STR, 0, OFF(provenance.source_params_sha256)},    \
    {"provenance", "source_gains_sha256", K_STR, 0, OFF(provenance.source_gains_sha256)},      \
    {"provenance", "created", K_STR, 0, OFF(provenance.created)},                              \
    {"provenance", "package_version", K_STR, 0, OFF(provenance.package_version)},              \
    {"provenance", "generator", K_STR, 0, OFF(provenance.generator)}

#define MODEL_KEYS(OFF)                                                                        \
    {"model", "lengths", K_F64, 5, OFF(model.lengths)},                                        \
    {"model", "mass", K_F64, 4, OFF(model.mass)},                                              \
    {"model", "inertia", K_F64, 4, OFF(model.inertia)},                                        \
    {"model", "com_distance", K_F64, 4, OFF(model.com_distance)},                              \
    {"model", "com_angle", K_F64, 4, OFF(model.com_angle)},                                    \
    {"model", "payload_mass", K_F64, 0, OFF(model.payload_mass)},                              \
    {"model", "gravity", K_F64, 2, OFF(model.gravity)},                                        \
    {"model", "working_mode", K_I32, 2, OFF(model.working_mode)},                              \
    {"model", "assembly_mode", K_I32, 0, OFF(model.assembly_mode)},                            \
    {"actuators", "gear_ratio", K_F64, 2, OFF(model.act.gear_ratio)},                          \
    {"actuators", "efficiency", K_F64, 2, OFF(model.act.efficiency)},                          \
    {"actuators", "torque_constant", K_F64, 2, OFF(model.act.torque_constant)},                \
    {"actuators", "torque_limit", K_F64, 2, OFF(model.act.torque_limit)},                      \
    {"actuators", "encoder_counts", K_F64, 2, OFF(model.act.encoder_counts)},                  \
    {"actuators", "armature", K_F64, 2, OFF(model.act.armature)},                              \
    {"actuators", "viscous", K_F64, 2, OFF(model.act.viscous)},                                \
    {"actuators", "coulomb", K_F64, 2, OFF(model.act.coulomb)},                                \
    {"actuators", "stribeck_static", K_F64, 2, OFF(model.act.stribeck_static)},                \
    {"actuators", "stribeck_velocity", K_F64, 2, OFF(model.act.stribeck_velocity)},            \
    {"actuators", "coulomb_smoothing", K_F64, 2, OFF(model.act.coulomb_smoothing)}

static const key_spec GAIN_KEYS[] = {
    PROVENANCE_KEYS(GF),
    {"controller", "rate_hz", K_F64, 0, GF(controller.rate_hz)},
    {"controller", "quantize", K_BOOL, 0, GF(controller.quantize)},
    {"controller", "velocity_cutoff_hz", K_F64, 0, GF(controller.velocity_cutoff_hz)},
    {"controller", "delay_ticks", K_I32, 0, GF(controller.delay_ticks)},
    {"controller", "integral_limit", K_F64, 0, GF(controller.integral_limit)},
    {"controller", "saturate", K_BOOL, 0, GF(controller.saturate)},
    {"gains", "kp", K_F64, 2, GF(gains.kp)},
    {"gains", "kv", K_F64, 2, GF(gains.kv)},
    {"gains", "ki", K_F64, 2, GF(gains.ki)},
    {"limits", "max_velocity", K_F64, 2, GF(limits.max_velocity)},
    {"limits", "singularity_margin", K_F64, 0, GF(limits.singularity_margin)},
    MODEL_KEYS(GF),
};
static const char *const GAIN_SECTIONS[] = {"provenance", "controller", "gains", "limits",
                                            "model", "actuators", "checksum"};

static const key_spec PLANT_KEYS[] = {PROVENANCE_KEYS(PF), MODEL_KEYS(PF)};
static const char *const PLANT_SECTIONS[] = {"provenance", "model", "actuators", "checksum"};

#define N_GAIN_KEYS (sizeof GAIN_KEYS / sizeof GAIN_KEYS[0])
#define N_PLANT_KEYS (sizeof PLANT_KEYS / sizeof PLANT_KEYS[0])
#define MAX_KEYS 64

typedef struct {
    const char *schema;
    const key_spec *keys;
    size_t n_keys;
    const char *const *sections;
    size_t n_sections;
} file_format;

static const file_format GAIN_FORMAT = {GAINS_SCHEMA, GAIN_KEYS, N_GAIN_KEYS, GAIN_SECTIONS,
                                        sizeof GAIN_SECTIONS / sizeof GAIN_SECTIONS[0]};
static const file_format PLANT_FORMAT = {PLANT_SCHEMA, PLANT_KEYS, N_PLANT_KEYS, PLANT_SECTIONS,
                                         sizeof PLANT_SECTIONS / sizeof PLANT_SECTIONS[0]};

/* ------------------------------------------------------------------------------------------ */

static const struct {
    const char *name;
    const char *summary;
} STATUS[FB_ERR_COUNT_] = {
    {"FB_OK", "ok"},
    {"FB_ERR_IO", "cannot read the file"},
    {"FB_ERR_TOO_LARGE", "file too large"},
    {"FB_ERR_ENCODING", "not printable ASCII"},
    {"FB_ERR_SYNTAX", "syntax error"},
    {"FB_ERR_SCHEMA", "wrong or missing schema"},
    {"FB_ERR_UNKNOWN_SECTION", "unknown section"},
    {"FB_ERR_UNKNOWN_KEY", "unknown key"},
    {"FB_ERR_DUPLICATE_KEY", "duplicate key or section"},
    {"FB_ERR_MISSING_KEY", "missing key"},
    {"FB_ERR_TYPE", "wrong value type or length"},
    {"FB_ERR_CHECKSUM", "bad checksum"},
    {"FB_ERR_NONFINITE", "NaN or inf"},
    {"FB_ERR_NONPOSITIVE_GAIN", "non-positive gain"},
    {"FB_ERR_UNSTABLE_GAINS", "gains outside the stability region"},
    {"FB_ERR_LIMIT_EXCEEDS_ACTUATOR", "limit beyond the actuator's rating"},
    {"FB_ERR_INVALID_VALUE", "value out of range"},
};

const char *fb_status_name(fb_status code)
{
    return (code >= 0 && code < FB_ERR_COUNT_) ? STATUS[code].name : "FB_ERR_UNKNOWN";
}

const char *fb_status_summary(fb_status code)
{
    return (code >= 0 && code < FB_ERR_COUNT_) ? STATUS[code].summary : "unknown error";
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
                     STATUS[code].summary, detail);
        else
            snprintf(err->message, sizeof err->message, "%s: %s", STATUS[code].summary, detail);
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

static const char *expected_name(const key_spec *k)
{
    switch (k->kind) {
    case K_F64: return k->count ? "an array of numbers" : "a number";
    case K_I32: return k->count ? "an array of integers" : "an integer";
    case K_BOOL: return "true or false";
    case K_STR: return "a string";
    }
    return "?";
}

/* Store v into the field of key k; FB_ERR_TYPE if it does not fit. */
static fb_status store(const key_spec *k, const value *v, char *base, fb_error *err, int line)
{
    char *field = base + k->offset;
    int i;
    switch (k->kind) {
    case K_STR:
        if (v->type != V_STR) break;
        if (v->str_len >= FB_STR_MAX)
            return fail(err, FB_ERR_TYPE, line, "%s.%s: string longer than %d characters",
                        k->section, k->key, FB_STR_MAX - 1);
        memcpy(field, v->str, v->str_len);
        field[v->str_len] = '\0';
        return FB_OK;
    case K_BOOL:
        if (v->type != V_BOOL) break;
        *(int *)(void *)field = v->boolean;
        return FB_OK;
    case K_F64:
    case K_I32: {
        int want = k->count ? k->count : 1;
        if (k->count ? v->type != V_ARRAY : v->type != V_NUM) break;
        if (v->count != want)
            return fail(err, FB_ERR_TYPE, line, "%s.%s: expected %d numbers, got %d", k->section,
                        k->key, want, v->count);
        for (i = 0; i < want; ++i) {
            if (k->kind == K_F64) {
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

static fb_status parse(const file_format *fmt, const char *text, size_t length, char *base,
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
    for (i = 0; i < fmt->n_keys; ++i)
        if (!seen_key[i])
            return fail(err, FB_ERR_MISSING_KEY, 0, "%s.%s", fmt->keys[i].section,
                        fmt->keys[i].key);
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

/* ---- semantic validation ---------------------------------------------------------------- */

static fb_status check_finite(const file_format *fmt, const char *base, fb_error *err)
{
    size_t i;
    int j;
    for (i = 0; i < fmt->n_keys; ++i) {
        const key_spec *k = &fmt->keys[i];
        const double *x = (const double *)(const void *)(base + k->offset);
        if (k->kind != K_F64) continue;
        for (j = 0; j < (k->count ? k->count : 1); ++j)
            if (!isfinite(x[j]))
                return fail(err, FB_ERR_NONFINITE, 0, "%s.%s[%d] is %g", k->section, k->key, j,
                            x[j]);
    }
    return FB_OK;
}

#define CHECK_ALL(arr, n, cond, what)                                                          \
    do {                                                                                       \
        int i_;                                                                                \
        for (i_ = 0; i_ < (n); ++i_) {                                                         \
            double x = (arr)[i_];                                                              \
            if (!(cond))                                                                       \
                return fail(err, FB_ERR_INVALID_VALUE, 0, "%s[%d] = %g: must be %s", what, i_, \
                            x, #cond);                                                         \
        }                                                                                      \
    } while (0)

fb_status fb_validate_model(const fb_model *m, fb_error *err)
{
    const fb_actuators *a = &m->act;
    static const int modes[4][2] = {{-1, 1}, {1, -1}, {1, 1}, {-1, -1}};
    int i, mode_ok = 0;
    CHECK_ALL(m->lengths, 5, x > 0, "model.lengths");
    CHECK_ALL(m->mass, 4, x > 0, "model.mass");
    CHECK_ALL(m->inertia, 4, x >= 0, "model.inertia");
    CHECK_ALL(m->com_distance, 4, x >= 0, "model.com_distance");
    CHECK_ALL(&m->payload_mass, 1, x >= 0, "model.payload_mass");
    CHECK_ALL(a->gear_ratio, 2, x > 0, "actuators.gear_ratio");
    CHECK_ALL(a->efficiency, 2, x > 0 && x <= 1, "actuators.efficiency");
    CHECK_ALL(a->torque_constant, 2, x > 0, "actuators.torque_constant");
    CHECK_ALL(a->torque_limit, 2, x > 0, "actuators.torque_limit");
    CHECK_ALL(a->encoder_counts, 2, x > 0, "actuators.encoder_counts");
    CHECK_ALL(a->armature, 2, x >= 0, "actuators.armature");
    CHECK_ALL(a->viscous, 2, x >= 0, "actuators.viscous");
    CHECK_ALL(a->coulomb, 2, x >= 0, "actuators.coulomb");
    CHECK_ALL(a->stribeck_static, 2, x >= 0, "actuators.stribeck_static");
    CHECK_ALL(a->stribeck_velocity, 2, x > 0, "actuators.stribeck_velocity");
    CHECK_ALL(a->coulomb_smoothing, 2, x > 0, "actuators.coulomb_smoothing");
    if (m->lengths[0] > m->lengths[1] + m->lengths[2] + m->lengths[3] + m->lengths[4])
        return fail(err, FB_ERR_INVALID_VALUE, 0,
                    "model.lengths: base L1 = %g longer than the other links together",
                    m->lengths[0]);
    for (i = 0; i < 4; ++i)
        if (m->working_mode[0] == modes[i][0] && m->working_mode[1] == modes[i][1]) mode_ok = 1;
    if (!mode_ok)
        return fail(err, FB_ERR_INVALID_VALUE, 0,
                    "model.working_mode = [%d, %d]: each must be -1 or 1", m->working_mode[0],
                    m->working_mode[1]);
    if (m->assembly_mode != 1 && m->assembly_mode != -1)
        return fail(err, FB_ERR_INVALID_VALUE, 0, "model.assembly_mode = %d: must be -1 or 1",
                    m->assembly_mode);
    return FB_OK;
}

fb_status fb_validate_gain_file(const fb_gain_file *gf, fb_error *err)
{
    const fb_gains *g = &gf->gains;
    const fb_config *cfg = &gf->controller;
    fb_status st;
    int j;

    st = check_finite(&GAIN_FORMAT, (const char *)gf, err);
    if (st != FB_OK) return st;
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
    for (j = 0; j < 2; ++j)
        if (!(g->kv[j] * g->kp[j] > g->ki[j]))
            return fail(err, FB_ERR_UNSTABLE_GAINS, 0,
                        "joint %d: kv*kp = %g <= ki = %g (s^3 + kv s^2 + kp s + ki is not "
                        "Hurwitz)", j == 0 ? 2 : 5, g->kv[j] * g->kp[j], g->ki[j]);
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
    if (!(cfg->rate_hz > 0 && cfg->rate_hz <= 20000))
        return fail(err, FB_ERR_INVALID_VALUE, 0, "controller.rate_hz = %g: must be in (0, 20000]",
                    cfg->rate_hz);
    if (!(cfg->velocity_cutoff_hz >= 0))
        return fail(err, FB_ERR_INVALID_VALUE, 0,
                    "controller.velocity_cutoff_hz = %g: must be >= 0 (0: no filter)",
                    cfg->velocity_cutoff_hz);
    if (cfg->delay_ticks != 0 && cfg->delay_ticks != 1)
        return fail(err, FB_ERR_INVALID_VALUE, 0, "controller.delay_ticks = %d: must be 0 or 1",
                    cfg->delay_ticks);
    if (!(cfg->integral_limit > 0))
        return fail(err, FB_ERR_INVALID_VALUE, 0, "controller.integral_limit = %g: must be > 0",
                    cfg->integral_limit);
    CHECK_ALL(gf->limits.max_velocity, 2, x > 0, "limits.max_velocity");
    CHECK_ALL(&gf->limits.singularity_margin, 1, x > 0 && x < 1, "limits.singularity_margin");
    st = fb_validate_model(&gf->model, err);
    if (st != FB_OK) return st;
    ok(err);
    return FB_OK;
}

fb_status fb_parse_gain_file(const char *text, size_t length, fb_gain_file *out, fb_error *err)
{
    fb_status st;
    memset(out, 0, sizeof *out);
    if (length > FB_GAIN_FILE_MAX_BYTES)
        return fail(err, FB_ERR_TOO_LARGE, 0, "%lu bytes > %d", (unsigned long)length,
                    FB_GAIN_FILE_MAX_BYTES);
    st = parse(&GAIN_FORMAT, text, length, (char *)out, err);
    if (st != FB_OK) return st;
    return fb_validate_gain_file(out, err);
}

fb_status fb_parse_plant_file(const char *text, size_t length, fb_plant_file *out, fb_error *err)
{
    fb_status st;
    memset(out, 0, sizeof *out);
    if (length > FB_GAIN_FILE_MAX_BYTES)
        return fail(err, FB_ERR_TOO_LARGE, 0, "%lu bytes > %d", (unsigned long)length,
                    FB_GAIN_FILE_MAX_BYTES);
    st = parse(&PLANT_FORMAT, text, length, (char *)out, err);
    if (st != FB_OK) return st;
    st = check_finite(&PLANT_FORMAT, (const char *)out, err);
    if (st != FB_OK) return st;
    st = fb_validate_model(&out->model, err);
    if (st == FB_OK) ok(err);
    return st;
}

/* Read at most FB_GAIN_FILE_MAX_BYTES + 1 bytes of path into buf. */
static fb_status read_file(const char *path, char *buf, size_t *length, fb_error *err)
{
    FILE *f = fopen(path, "rb");
    size_t n;
    if (!f) return fail(err, FB_ERR_IO, 0, "%s: %s", path, strerror(errno));
    n = fread(buf, 1, FB_GAIN_FILE_MAX_BYTES + 1, f);
    if (ferror(f)) {
        fclose(f);
        return fail(err, FB_ERR_IO, 0, "%s: read error", path);
    }
    fclose(f);
    if (n > FB_GAIN_FILE_MAX_BYTES)
        return fail(err, FB_ERR_TOO_LARGE, 0, "%s: larger than %d bytes", path,
                    FB_GAIN_FILE_MAX_BYTES);
    *length = n;
    return FB_OK;
}

/* The loaders read into a static buffer (not reentrant; they run before the control loop). */
fb_status fb_load_gain_file(const char *path, fb_gain_file *out, fb_error *err)
{
    static char buf[FB_GAIN_FILE_MAX_BYTES + 1];
    size_t n = 0;
    fb_status st = read_file(path, buf, &n, err);
    if (st != FB_OK) return st;
    return fb_parse_gain_file(buf, n, out, err);
}

fb_status fb_load_plant_file(const char *path, fb_plant_file *out, fb_error *err)
{
    static char buf[FB_GAIN_FILE_MAX_BYTES + 1];
    size_t n = 0;
    fb_status st = read_file(path, buf, &n, err);
    if (st != FB_OK) return st;
    return fb_parse_plant_file(buf, n, out, err);
}
