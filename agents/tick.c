/* The agent process's common feedback tick in C (agents/tick.py): a States payload scanned by its template,
 * the tube feedback u = u_bar - k (x - x_bar) of eq. (15), and the Commands payload rendered by its template.
 * The same bytes as protocol/codec.py's Template.scan and render_values and AgentController.feedback_values:
 * the same checks (canonical ints, finite floats, fixed bytes equal) and the same IEEE operations in the same
 * order (compiled with -ffp-contract=off, so no multiply-add is fused).  -1: the Python path decides.
 *
 * A program (agents/tick.py: program) is a template as data, little-endian:
 *   u32 parts, then per part: u32 len, the len bytes before it, u8 kind (0 int, 1 float, 2 array),
 *   u8 source (tk_answer: 0 tick, 1 u, 2 x_bar, 3 u_bar), u32 count (an array's values); then u32 len, the tail.
 * Arrays travel as little-endian float64 (the module is used on such hosts only). */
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
        } else if (kind == 1) {
            uint64_t bits = 0;
            double d;
            if (data[pos] != 0xcb || pos + 9 > n || nf >= fcap)
                return -1;
            for (int i = 1; i <= 8; i++)
                bits = bits << 8 | data[pos + i];
            memcpy(&d, &bits, 8);
            if (!isfinite(d))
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

static int put_uint(uint8_t *o, uint64_t v) { /* msgpack's shortest form, as msgpack.packb writes it */
    int w;
    if (v < 0x80) {
        o[0] = (uint8_t)v;
        return 1;
    }
    if (v <= 0xff) { o[0] = 0xcc; w = 1; }
    else if (v <= 0xffff) { o[0] = 0xcd; w = 2; }
    else if (v <= 0xffffffffULL) { o[0] = 0xce; w = 4; }
    else { o[0] = 0xcf; w = 8; }
    for (int i = 0; i < w; i++)
        o[w - i] = (uint8_t)(v >> (8 * i));
    return 1 + w;
}

/* The Commands of `tick` for ns hosted agents: agent s has its x at xs + meta[4s], n = meta[4s+1], m =
 * meta[4s+2] (m <= n) and feedback rate meta[4s+3]; plans[s] holds the rows x_bar(t) of the plan's sampling
 * period, rate x n values, then u_bar (m values); k[s] its gain.  Written to out (cap bytes): its length, or -1. */
int64_t tk_answer(const uint8_t *prog, int64_t tick, const double *xs, int64_t ns, const int64_t *meta,
                  const double *const *plans, const double *k, uint8_t *out, int64_t cap) {
    const uint8_t *p = prog;
    uint32_t parts = rd32(p);
    int64_t pos = 0;
    p += 4;
    if (tick < 0)
        return -1;
    for (uint32_t part = 0; part < parts; part++) {
        uint32_t len = rd32(p);
        p += 4;
        if (pos + (int64_t)len + 9 > cap)
            return -1;
        memcpy(out + pos, p, len);
        pos += len;
        p += len;
        uint8_t kind = p[0], source = p[1];
        uint32_t count = rd32(p + 2);
        p += 6;
        if (kind == 0) {
            if (source != 0)
                return -1;
            pos += put_uint(out + pos, (uint64_t)tick);
            continue;
        }
        if (kind != 2 || source < 1 || source > 3)
            return -1;
        int64_t total = 0;
        for (int64_t s = 0; s < ns; s++)
            total += source == 2 ? meta[4 * s + 1] : meta[4 * s + 2];
        if (total != (int64_t)count || pos + 8 * total > cap)
            return -1;
        uint8_t *o = out + pos;
        double v;
        int64_t at = 0;
        for (int64_t s = 0; s < ns; s++) {
            const double *x = xs + meta[4 * s], *plan = plans[s];
            int64_t n = meta[4 * s + 1], m = meta[4 * s + 2], rate = meta[4 * s + 3];
            if (m > n || rate < 1)
                return -1;
            const double *x_bar = plan + (tick % rate) * n, *u_bar = plan + rate * n;
            int64_t cnt = source == 2 ? n : m;
            for (int64_t i = 0; i < cnt; i++) {
                if (source == 1)
                    v = u_bar[i] - k[s] * (x[i] - x_bar[i]); /* kappa_i = -k_i (e - e_bar), eq. (15) */
                else
                    v = source == 2 ? x_bar[i] : u_bar[i];
                if (!isfinite(v))
                    return -1;
                memcpy(o + 8 * (at + i), &v, 8);
            }
            at += cnt;
        }
        pos += 8 * total;
    }
    uint32_t len = rd32(p);
    if (pos + (int64_t)len > cap || pos + (int64_t)len > MAX_PAYLOAD)
        return -1;
    memcpy(out + pos, p + 4, len);
    return pos + len;
}
