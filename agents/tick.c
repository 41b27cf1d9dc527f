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

/* A hosted session's row (agents/session.py, AgentSession._row): what AgentSession.quick checks, kept as data
 * by the session wherever it changes (a row is disarmed when the phase, the state, the controller, the clock,
 * the run id or the waiting mark change, and re-armed by Python at the next tick). */
enum { R_ARMED, R_LAST, R_MAX, R_RATE, R_REALTIME, R_RUN, R_STEP_A, R_PLAN_A, R_STEP_B, R_PLAN_B, R_SIZE };

/* The context of tk_tick, an int64 array built by agents/tick.py (Tick.bind). */
enum { C_SCAN, C_SPROG, C_CPROG, C_INTS, C_FLOATS, C_FCAP, C_NS, C_META, C_ROWS, C_PLANS, C_K, C_OUT, C_CAP,
       C_TICK_AT, C_RUN, C_STARTS, C_SIZE };

typedef int64_t (*scan_fn)(const uint8_t *, const uint8_t *, int64_t, int64_t *, double *, int64_t);

/* The whole common tick of a host's sessions in one call: the States scanned by its template, every row's
 * checks (AgentSession.quick: armed, run id, 0 <= last < tick <= max, the tick after the last in lockstep or
 * within a sampling period of it in realtime, the plan of the tick's instant among the row's two), eq. (15)
 * and the Commands rendered (tk_answer); then each row's last tick = tick, and ctx[C_STARTS] = 1 if the tick
 * starts a sampling period for one of them.  Returns the payload's length; -1: the full path decides; -2 - s:
 * row s is not armed (Python arms it, or gives way, and calls again).  Nothing is written before success. */
int64_t tk_tick(int64_t *ctx, const uint8_t *data, int64_t len) {
    int64_t *ints = (int64_t *)ctx[C_INTS];
    double *floats = (double *)ctx[C_FLOATS];
    int64_t ns = ctx[C_NS], **rows = (int64_t **)ctx[C_ROWS];
    const double **plans = (const double **)ctx[C_PLANS];
    for (int64_t s = 0; s < ns; s++)
        if (!rows[s][R_ARMED])
            return -2 - s;
    if (((scan_fn)ctx[C_SCAN])((const uint8_t *)ctx[C_SPROG], data, len, ints, floats, ctx[C_FCAP]) < 0)
        return -1;
    int64_t tick = ints[ctx[C_TICK_AT]], starts = 0;
    for (int64_t s = 0; s < ns; s++) {
        const int64_t *r = rows[s];
        int64_t last = r[R_LAST], rate = r[R_RATE];
        if (r[R_RUN] != ctx[C_RUN] || last < 0 || tick <= last || tick > r[R_MAX] || rate < 1)
            return -1;
        if (r[R_REALTIME] ? tick - last > rate : tick != last + 1)
            return -1;
        int64_t step = tick / rate;
        if (step == r[R_STEP_A] && r[R_PLAN_A])
            plans[s] = (const double *)r[R_PLAN_A];
        else if (step == r[R_STEP_B] && r[R_PLAN_B])
            plans[s] = (const double *)r[R_PLAN_B];
        else
            return -1;
        starts |= last / rate != step;
    }
    int64_t n = tk_answer((const uint8_t *)ctx[C_CPROG], tick, floats, ns, (const int64_t *)ctx[C_META], plans,
                          (const double *)ctx[C_K], (uint8_t *)ctx[C_OUT], ctx[C_CAP]);
    if (n < 0)
        return -1;
    for (int64_t s = 0; s < ns; s++)
        rows[s][R_LAST] = tick;
    ctx[C_STARTS] = starts;
    return n;
}
