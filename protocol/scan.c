/* A payload scanned by its template in C (protocol/native.py): the varying fields of a message whose encoding
 * equals the template's outside them, with the checks of protocol/codec.py's Template.scan (the fixed bytes equal,
 * canonical msgpack ints, finite floats and arrays' values).  -1: the Python path decides.  Used by the agents'
 * feedback tick (agents/tick.c renders the answer) and by the plant's common Commands.
 *
 * A program (protocol/native.py: program) is a template as data, little-endian:
 *   u32 parts, then per part: u32 len, the len bytes before it, u8 kind (0 int, 1 float, 2 array, 3 float >= 0),
 *   u8 source (agents/tick.c's tk_answer: 0 tick, 1 u, 2 x_bar, 3 u_bar), u32 count (an array's values); then
 *   u32 len, the tail.
 * Arrays (of any shape: their values in order) travel as little-endian float64 (the module is used on such hosts
 * only). */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_PAYLOAD 65536
#define INT_MAX63 0x7fffffffffffffffULL

static uint32_t rd32(const uint8_t *p) {
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}

/* The varying fields of `data` as the program's template reads them: ints into `ints`, floats and arrays'
 * values into `floats` (at most fcap), in the order of the parts.  Returns the floats written, or -1. */
int64_t tk_scan(const uint8_t *prog, const uint8_t *data, int64_t n, int64_t *ints, double *floats, int64_t fcap) {
    const uint8_t *p = prog;
    uint32_t parts = rd32(p);
    int64_t pos = 0, nf = 0, ni = 0;
    p += 4;
    if (n > MAX_PAYLOAD)
        return -1;
    for (uint32_t k = 0; k < parts; k++) {
        uint32_t len = rd32(p);
        p += 4;
        if (pos + (int64_t)len > n || memcmp(data + pos, p, len) != 0)
            return -1;
        pos += len;
        p += len;
        uint8_t kind = p[0];
        uint32_t count = rd32(p + 2);
        p += 6;
        if (pos >= n)
            return -1;
        if (kind == 0) {
            uint8_t b = data[pos];
            uint64_t v = 0, least;
            int w;
            if (b < 0x80) {
                ints[ni++] = b;
                pos += 1;
                continue;
            }
            switch (b) {
            case 0xcc: w = 1; least = 0x80; break;
            case 0xcd: w = 2; least = 0x100; break;
            case 0xce: w = 4; least = 0x10000; break;
            case 0xcf: w = 8; least = 0x100000000ULL; break;
            default: return -1;
            }
            if (pos + 1 + w > n)
                return -1;
            for (int i = 0; i < w; i++)
                v = v << 8 | data[pos + 1 + i];
            if (v < least || v > INT_MAX63)
                return -1;
            ints[ni++] = (int64_t)v;
            pos += 1 + w;
        } else if (kind == 1 || kind == 3) {
            uint64_t bits = 0;
            double d;
            if (data[pos] != 0xcb || pos + 9 > n || nf >= fcap)
                return -1;
            for (int i = 1; i <= 8; i++)
                bits = bits << 8 | data[pos + i];
            memcpy(&d, &bits, 8);
            if (!isfinite(d) || (kind == 3 && !(d >= 0.0)))
                return -1;
            floats[nf++] = d;
            pos += 9;
        } else {
            if (pos + 8 * (int64_t)count > n || nf + (int64_t)count > fcap)
                return -1;
            memcpy(floats + nf, data + pos, 8 * (size_t)count);
            for (uint32_t i = 0; i < count; i++)
                if (!isfinite(floats[nf + i]))
                    return -1;
            nf += count;
            pos += 8 * (int64_t)count;
        }
    }
    uint32_t len = rd32(p);
    if (pos + (int64_t)len != n || memcmp(data + pos, p + 4, len) != 0)
        return -1;
    return nf;
}
