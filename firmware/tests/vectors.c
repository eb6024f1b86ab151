/* Parses the line-oriented vector format described at the top of protocol/vectors/frames.vec. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "vectors.h"

static uint32_t parse_hex(const char *s, uint8_t *out)
{
    uint32_t n = 0;
    while (*s && n < VEC_BYTES) {
        while (*s == ' ')
            s++;
        if (!s[0] || !s[1] || s[0] == '\n')
            break;
        char byte[3] = {s[0], s[1], 0};
        out[n++] = (uint8_t)strtoul(byte, NULL, 16);
        s += 2;
    }
    return n;
}

int vectors_load(struct vec *out, int max)
{
    const char *dir = getenv("VECTORS_DIR");
    char path[512], line[2048];
    snprintf(path, sizeof(path), "%s/frames.vec", dir ? dir : "../protocol/vectors");
    FILE *f = fopen(path, "r");
    if (!f)
        return -1;
    int n = 0;
    struct vec *v = NULL;
    while (fgets(line, sizeof(line), f)) {
        line[strcspn(line, "\n")] = 0;
        if (line[0] == '#' || line[0] == 0)
            continue;
        char *sp = strchr(line, ' ');
        const char *arg = sp ? sp + 1 : "";
        if (sp)
            *sp = 0;
        if (!strcmp(line, "vector")) {
            if (n >= max)
                break;
            v = &out[n++];
            memset(v, 0, sizeof(*v));
            v->seq = v->msg_id = v->crc = v->frames = v->errors = v->error_field = -1;
            snprintf(v->name, sizeof(v->name), "%s", arg);
        } else if (!v) {
            continue;
        } else if (!strcmp(line, "end")) {
            v = NULL;
        } else if (!strcmp(line, "wire")) {
            v->wire_len = parse_hex(arg, v->wire);
        } else if (!strcmp(line, "expect")) {
            snprintf(v->expect, sizeof(v->expect), "%s", arg);
        } else if (!strcmp(line, "seq")) {
            v->seq = atoi(arg);
        } else if (!strcmp(line, "msg")) {
            snprintf(v->msg, sizeof(v->msg), "%s", arg);
        } else if (!strcmp(line, "msg_id")) {
            v->msg_id = atoi(arg);
        } else if (!strcmp(line, "field") && v->nfields < VEC_FIELDS) {
            char name[32];
            unsigned long value;
            if (sscanf(arg, "%31s %lu", name, &value) == 2) {
                snprintf(v->field_name[v->nfields], 32, "%s", name);
                v->field_value[v->nfields++] = (uint32_t)value;
            }
        } else if (!strcmp(line, "reply")) {
            v->reply_len = parse_hex(arg, v->reply);
        } else if (!strcmp(line, "error")) {
            sscanf(arg, "%31s %d", v->error, &v->error_field);
        } else if (!strcmp(line, "raw")) {
            v->raw_len = parse_hex(arg, v->raw);
        } else if (!strcmp(line, "encoded")) {
            v->encoded_len = parse_hex(arg, v->encoded);
        } else if (!strcmp(line, "crc_input")) {
            v->crc_input_len = parse_hex(arg, v->crc_input);
        } else if (!strcmp(line, "crc")) {
            v->crc = (int)strtol(arg, NULL, 16);
        } else if (!strcmp(line, "frames")) {
            v->frames = atoi(arg);
        } else if (!strcmp(line, "errors")) {
            v->errors = atoi(arg);
        }
    }
    fclose(f);
    return n;
}
