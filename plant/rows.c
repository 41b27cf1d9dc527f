/* trajectory.csv's rows in C (plant/rows.py): each float as Python's repr writes it, the shortest decimal that
   reads back to it and the nearest of those, so the same text as the recorder's Python path at an eighth of its cost.
   1e-15 <= |x| < 2^55: exact integer arithmetic (x = m 2^e scaled by 10^k to 17 integer digits, 4m 5^k / 2^s with
   4 m 5^k < 2^127; [lo, hi]: the 17-digit integers that read back to x, under round-half-even; the one with the
   most trailing zeros, the nearest to x of those). Other values (tiny, huge, inf, NaN) through CPython's
   own PyOS_double_to_string, hence loaded with the GIL held (ctypes.PyDLL). */
#include <stdint.h>
#include <string.h>
#include <math.h>

typedef unsigned __int128 u128;
char *PyOS_double_to_string(double val, char format_code, int precision, int flags, int *type);
void PyMem_Free(void *p);
#define Py_DTSF_ADD_DOT_0 0x02

#define KMAX 31                                      /* 5^31 < 2^72: 4m 5^k < 2^127 */
static u128 P10[KMAX + 1], P5[KMAX + 1];
static int ready;

static void init(void) {
    P10[0] = P5[0] = 1;
    for (int i = 1; i <= KMAX; i++) { P10[i] = P10[i - 1] * 10; P5[i] = P5[i - 1] * 5; }
    ready = 1;
}

static const char PAIRS[201] =
    "00010203040506070809101112131415161718192021222324252627282930313233343536373839"
    "40414243444546474849505152535455565758596061626364656667686970717273747576777879"
    "8081828384858687888990919293949596979899";

static void eight(uint32_t v, char *o) {             /* v < 10^8 as 8 digits */
    uint32_t a = v / 10000, b = v % 10000;
    memcpy(o, PAIRS + 2 * (a / 100), 2); memcpy(o + 2, PAIRS + 2 * (a % 100), 2);
    memcpy(o + 4, PAIRS + 2 * (b / 100), 2); memcpy(o + 6, PAIRS + 2 * (b % 100), 2);
}

/* the repr of a finite x > 0 in the exact range into o; its length, or 0 outside the range */
static int shortest(double x, char *o) {
    uint64_t bits;
    memcpy(&bits, &x, 8);
    int be = (int)((bits >> 52) & 0x7ff);
    uint64_t f = bits & ((1ULL << 52) - 1);
    if (be == 0) return 0;
    uint64_t m = f | (1ULL << 52);
    int e = be - 1075;                                /* x = m 2^e; x 10^k = 4m 5^k / 2^s, s = 2 - e - k */
    int k = 16 - (((be - 1023) * 78913) >> 18);      /* 16 - floor(log10 2^E) (E's floor(E log10 2)), then */
    u128 ax = 0;                                      /* adjusted so that 10^16 <= x 10^k < 10^17 */
    int s = 0;
    for (int tries = 0; tries < 3; tries++) {
        s = 2 - e - k;
        if (k < 0 || k > KMAX || s < 0 || s > 126) return 0;
        ax = (u128)(4 * m) * P5[k];
        uint64_t v = (uint64_t)(ax >> s);
        if (v < (uint64_t)P10[16]) k++;
        else if (v >= (uint64_t)P10[17]) k--;
        else break;
        ax = 0;
    }
    if (ax == 0) return 0;
    u128 mask = (((u128)1) << s) - 1;
    u128 alo = (u128)(4 * m - ((f == 0 && be > 1) ? 1 : 2)) * P5[k], ahi = (u128)(4 * m + 2) * P5[k];
    int in = (m & 1) == 0;                            /* an even m takes the halfway points (round-half-even) */
    uint64_t lo = (uint64_t)(alo >> s) + ((in ? (alo & mask) != 0 : 1));  /* [lo, hi]: the 17-digit integers */
    uint64_t hi = (uint64_t)(ahi >> s) - ((!in && (ahi & mask) == 0) ? 1 : 0);  /* that read back to x */
    int j = 0;
    while (j < 17) {                                  /* the most trailing zeros any number in [lo, hi] has */
        uint64_t nl = (lo + 9) / 10, nh = hi / 10;
        if (nl > nh) break;
        lo = nl; hi = nh; j++;
    }
    /* the nearest of them to x, a tie to the even one: X = x 10^k = A + r / 2^s lies in [c0 p, (c0 + 1) p); the
       sign of 2X - (2 c0 + 1) p, from D = 2 (A - c0 p) - p and r (no product that could overflow) */
    uint64_t p = (uint64_t)P10[j], A = (uint64_t)(ax >> s), c0 = j ? A / p : A, best;
    u128 r = ax & mask, half = ((u128)1) << (s ? s - 1 : 0);
    int64_t D = 2 * (int64_t)(A - c0 * p) - (int64_t)p;
    int side = D >= 1 ? 1 : D <= -2 ? -1 : D == 0 ? (r > 0) : s == 0 ? -1 : (r > half) - (r < half);
    if (c0 < lo) best = c0 + 1;                       /* then lo = c0 + 1 */
    else if (c0 + 1 > hi) best = c0;                  /* then hi = c0 */
    else best = side > 0 ? c0 + 1 : side < 0 ? c0 : (c0 & 1) ? c0 + 1 : c0;
    uint64_t V = best * p;                            /* 10^15 < V <= 10^17 */
    char all[24];
    eight((uint32_t)(V % 100000000), all + 16);
    eight((uint32_t)(V / 100000000 % 100000000), all + 8);
    eight((uint32_t)(V / 10000000000000000ULL), all);
    int nd = V >= (uint64_t)P10[17] ? 18 : V >= (uint64_t)P10[16] ? 17 : 16, decpt = nd - k;
    char *dg = all + 24 - nd;
    while (nd > 1 && dg[nd - 1] == '0') nd--;
    int n = 0;
    if (decpt <= -4 || decpt > 16) {                  /* PyOS_double_to_string's 'r': exponent notation */
        o[n++] = dg[0];
        if (nd > 1) { o[n++] = '.'; memcpy(o + n, dg + 1, nd - 1); n += nd - 1; }
        int ex = decpt - 1;
        o[n++] = 'e';
        o[n++] = ex < 0 ? '-' : '+';
        if (ex < 0) ex = -ex;
        if (ex >= 100) { o[n++] = (char)('0' + ex / 100); ex %= 100; }
        o[n++] = (char)('0' + ex / 10);
        o[n++] = (char)('0' + ex % 10);
    } else if (decpt <= 0) {
        o[n++] = '0'; o[n++] = '.';
        for (int i = 0; i < -decpt; i++) o[n++] = '0';
        memcpy(o + n, dg, nd); n += nd;
    } else if (decpt >= nd) {
        memcpy(o + n, dg, nd); n += nd;
        for (int i = 0; i < decpt - nd; i++) o[n++] = '0';
        o[n++] = '.'; o[n++] = '0';
    } else {
        memcpy(o + n, dg, decpt); n += decpt;
        o[n++] = '.';
        memcpy(o + n, dg + decpt, nd - decpt); n += nd - decpt;
    }
    return n;
}

/* repr(x) into o (at most 32 bytes); its length, -1 if CPython could not */
static int repr(double x, char *o) {
    if (x == 0.0) {
        if (signbit(x)) { memcpy(o, "-0.0", 4); return 4; }
        memcpy(o, "0.0", 3); return 3;
    }
    if (isfinite(x)) {
        int neg = x < 0, n = shortest(neg ? -x : x, o + neg);
        if (n) { if (neg) o[0] = '-'; return n + neg; }
    }
    char *s = PyOS_double_to_string(x, 'r', 0, Py_DTSF_ADD_DOT_0, NULL);
    if (s == NULL) return -1;
    int n = (int)strlen(s);
    if (n > 32) n = -1; else memcpy(o, s, n);
    PyMem_Free(s);
    return n;
}

/* the floats of v, "," between them; the bytes written, -1 on failure (cap: 33 a float) */
int64_t tr_floats(const double *v, int64_t count, char *out) {
    if (!ready) init();
    char *o = out;
    for (int64_t i = 0; i < count; i++) {
        if (i) *o++ = ',';
        int n = repr(v[i], o);
        if (n < 0) return -1;
        o += n;
    }
    return o - out;
}

/* trajectory.csv's rows of `ticks` ticks: "%r,%d," + width "%r" + "\r\n" for (t[a], ids[r], data row r);
   the bytes written, -1 on failure. out: at least ticks * agents * (33 (width + 1) + 24) bytes. */
int64_t tr_rows(const double *t, const double *data, const int64_t *ids, int64_t ticks, int64_t agents,
                int64_t width, char *out) {
    if (!ready) init();
    char *o = out;
    for (int64_t a = 0; a < ticks; a++) {
        char tt[33];
        int tn = repr(t[a], tt);
        if (tn < 0) return -1;
        for (int64_t r = 0; r < agents; r++) {
            memcpy(o, tt, tn); o += tn; *o++ = ',';
            int64_t id = ids[r];
            char d[24]; int dn = 0;
            uint64_t u = id < 0 ? (uint64_t)(-(id + 1)) + 1 : (uint64_t)id;
            do { d[dn++] = (char)('0' + u % 10); u /= 10; } while (u);
            if (id < 0) *o++ = '-';
            while (dn) *o++ = d[--dn];
            const double *row = data + (a * agents + r) * width;
            for (int64_t c = 0; c < width; c++) {
                *o++ = ',';
                int n = repr(row[c], o);
                if (n < 0) return -1;
                o += n;
            }
            *o++ = '\r'; *o++ = '\n';
        }
    }
    return o - out;
}
