/* The agent process's common feedback tick in C (agents/tick.py): the tube feedback u = u_bar - k (x - x_bar) of
 * eq. (15) on the values protocol/scan.c read from the States, and the Commands payload rendered by its template.
 * The same bytes as protocol/codec.py's Template.render_values and AgentController.feedback_values: the same
 * IEEE operations in the same order (compiled with -ffp-contract=off, so no multiply-add is fused).  -1: the
 * Python path decides.  Its program is protocol/native.py's (the parts' sources: 0 tick, 1 u, 2 x_bar, 3 u_bar).
 * Arrays travel as little-endian float64 (the module is used on such hosts only). */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_PAYLOAD 65536

static uint32_t rd32(const uint8_t *p) {
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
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
