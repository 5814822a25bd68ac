/* Fast CSV number parsing and formatting for imutool.formats.csv (CPython buffer protocol, no numpy C API).
 *
 * parse(data, out, lines, colmap, nout, delim, skip_bad, max_line=unbounded) -> (rows, skipped, first_bad)
 *     Parses the complete lines of the bytes object ``data`` into the float64 buffer ``out``
 *     (rows x nout, C order) and the int64 buffer ``lines`` (0-based line index of each row in ``data``).
 *     ``colmap[i]`` is the output column of file field i (-1: field ignored, not parsed). An empty field
 *     becomes the NaN EMPTY (bit pattern 0x7ff8dead00000000) so that Python can tell "" from "nan".
 *     Blank lines and lines starting with '#' are skipped. A bad line (a field that is not a number,
 *     too few fields, extra non-empty fields) stops parsing unless skip_bad; first_bad is None or
 *     (line_index, field_index, token bytes, reason) with reason 0 = not a number, 1 = too few fields,
 *     2 = too many fields, 4 = an infinite value (1e400 overflows), 3 = a line longer than max_line bytes
 *     (never skipped; rows is then 0). Numbers of any length are read (CPython's conversion past 19 digits). ``delim`` is the byte code of the separator; 32 (space) means runs of blanks.
 *     Unless the separator is ',', a decimal comma ("9,81") is read as a decimal point. Fields may be
 *     quoted ("a, b" with "" for a quote); a quoted field does not span lines. The GIL is released while
 *     parsing (``data`` is an immutable bytes object), so threads can parse chunks in parallel.
 *
 * format_rows(values, ncols, specs, delim, out=None) -> bytes, or with ``out`` the number of bytes written
 *     Formats the float64 buffer ``values`` (rows x ncols, C order) as CSV lines, into a new bytes object
 *     or into the writable buffer ``out`` of at least rows * ncols * (MAX_FIELD + 1) + 1 bytes (reusing a
 *     buffer spares the page faults of fresh memory, which cost as much as the formatting). specs[j] < 0: the
 *     shortest of 15/16/17 significant digits that reads back to the same double; specs[j] = d >= 0:
 *     fixed point with d decimals, trailing zeros dropped. The NaN EMPTY is written as an empty field,
 *     any other NaN as "nan". The GIL is released while formatting, so threads can format blocks in parallel.
 *
 * Exactness: the fast paths compute m * 10^k / m / 10^k in x87 long double (64-bit mantissa, 10^k exact
 * for k <= 27) and round once more to double, which agrees with correctly rounded conversion except in
 * rare double-rounding ties (then 1 ulp off); anything outside the fast paths uses CPython's own
 * correctly rounded conversions.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <float.h>

/* The long double fast paths need x87-style 64-bit mantissas; elsewhere CPython's conversions do it all. */
#define EXTENDED (LDBL_MANT_DIG >= 64)

static const uint64_t EMPTY_BITS = 0x7ff8dead00000000ULL;
static long double P10[28];
static double POW10D[23];

static double empty_value(void) {
    double v;
    memcpy(&v, &EMPTY_BITS, sizeof v);
    return v;
}

/* ---------------------------------------------------------------- parsing */

/* Half the gap between ax and its neighbour on the side of r (ax > 0, normal, > 2^-960). */
static long double half_gap(double ax, long double r) {
    uint64_t bits;
    memcpy(&bits, &ax, sizeof bits);
    uint64_t exponent = (bits >> 52) & 0x7ff;
    int below = (bits & 0xfffffffffffffULL) == 0 && r < (long double)ax; /* a power of two: closer below */
    uint64_t half = (exponent - (below ? 54 : 53)) << 52;
    double h;
    memcpy(&h, &half, sizeof h);
    return h;
}

/* The number at s (sign, digits, '.', digits, exponent) up to the first character that cannot continue it
 * (*stop: there); with decimal_comma a ',' may stand for the decimal point. Returns 0 with *value when it
 * converts exactly here, 1 when it needs CPython's conversion (*stop then unset), -1 when malformed. */
static int scan_number(const char *s, const char *end, double *value, int decimal_comma, const char **stop) {
    const char *p = s;
    int negative = 0;
    if (p < end && (*p == '+' || *p == '-')) {
        negative = (*p == '-');
        p++;
    }
    uint64_t m = 0;
    int digits = 0, exp10 = 0, any = 0;
    while (p < end && *p == '0') { p++; any = 1; }
    while (p < end && *p >= '0' && *p <= '9') {
        if (digits < 19) { m = m * 10 + (uint64_t)(*p - '0'); digits++; } else { exp10++; if (*p != '0') return 1; }
        p++; any = 1;
    }
    if (p < end && (*p == '.' || (decimal_comma && *p == ','))) {
        p++;
        if (digits == 0) while (p < end && *p == '0') { p++; exp10--; any = 1; }
        while (p < end && *p >= '0' && *p <= '9') {
            if (digits < 19) { m = m * 10 + (uint64_t)(*p - '0'); digits++; exp10--; } else if (*p != '0') return 1;
            p++; any = 1;
        }
    }
    if (!any) return 1;
    if (p < end && (*p == 'e' || *p == 'E')) {
        p++;
        int eneg = 0, e = 0, edigits = 0;
        if (p < end && (*p == '+' || *p == '-')) { eneg = (*p == '-'); p++; }
        while (p < end && *p >= '0' && *p <= '9') {
            if (e < 10000) e = e * 10 + (*p - '0');
            p++; edigits++;
        }
        if (!edigits) return -1;
        exp10 += eneg ? -e : e;
    }
    *stop = p;
    if (m == 0) { *value = negative ? -0.0 : 0.0; return 0; }
    if (m < (1ULL << 53) && exp10 >= -22 && exp10 <= 22) { /* exact operands: one correct rounding */
        double d = exp10 >= 0 ? (double)m * POW10D[exp10] : (double)m / POW10D[-exp10];
        *value = negative ? -d : d;
        return 0;
    }
    if (!EXTENDED || exp10 > 27 || exp10 < -27) return 1;
    {
        long double r = exp10 >= 0 ? (long double)m * P10[exp10] : (long double)m / P10[-exp10];
        double d = (double)r;
        if (!(d > 1e-280) || !isfinite(d)) return 1;
        long double gap = half_gap(d, r), off = fabsl(r - (long double)d);
        if (gap - off < gap / 32) return 1; /* too close to a tie for double rounding to be safe */
        *value = negative ? -d : d;
        return 0;
    }
}

/* Parse [s, end) as a number; with decimal_comma a ',' may stand for the decimal point. ``*unlocked``: the
 * saved thread state while the GIL is released (NULL: held); the slow path takes the GIL back for its call. */
static int parse_number(const char *s, const char *end, double *value, int decimal_comma,
                        PyThreadState **unlocked) {
    const char *stop = NULL;
    int scanned = scan_number(s, end, value, decimal_comma, &stop);
    if (scanned == 0 && stop == end) return 0;
    if (scanned != 1 || (stop && stop != end)) return -1;
    {   /* CPython's conversion, for any length (a line is at most max_line bytes): 200 digits are a valid
         * float literal */
        if (*unlocked) PyEval_RestoreThread(*unlocked); /* CPython's conversion needs the GIL */
        char small[128], *buffer = small;
        int ok = 0;
        size_t n = (size_t)(end - s);
        if (n < sizeof small || (buffer = PyMem_Malloc(n + 1))) {
            memcpy(buffer, s, n);
            buffer[n] = 0;
            if (decimal_comma)
                for (size_t i = 0; i < n; i++)
                    if (buffer[i] == ',') buffer[i] = '.';
            char *parsed_end = NULL;
            double d = PyOS_string_to_double(buffer, &parsed_end, NULL);
            ok = !PyErr_Occurred() && parsed_end == buffer + n;
            if (ok) *value = d;
            if (buffer != small) PyMem_Free(buffer);
        }
        PyErr_Clear();
        if (*unlocked) *unlocked = PyEval_SaveThread();
        return ok ? 0 : -1;
    }
}

static int is_blank(char c) { return c == ' ' || c == '\t' || c == '\r'; }

static PyObject *parse(PyObject *self, PyObject *args) {
    Py_buffer out, lines;
    PyObject *data, *colmap_obj;
    Py_ssize_t nout;
    int delim, skip_bad;
    Py_ssize_t max_line = PY_SSIZE_T_MAX;
    if (!PyArg_ParseTuple(args, "Sw*w*Onip|n", &data, &out, &lines, &colmap_obj, &nout, &delim, &skip_bad,
                          &max_line))
        return NULL;
    PyObject *result = NULL, *first_bad = NULL;
    Py_ssize_t *colmap = NULL;
    PyObject *seq = PySequence_Fast(colmap_obj, "colmap must be a sequence");
    if (!seq) goto done;
    Py_ssize_t nfields = PySequence_Fast_GET_SIZE(seq);
    colmap = PyMem_Malloc(sizeof(Py_ssize_t) * (nfields ? nfields : 1));
    if (!colmap) { PyErr_NoMemory(); goto done; }
    Py_ssize_t last_needed = -1;
    for (Py_ssize_t i = 0; i < nfields; i++) {
        colmap[i] = PyLong_AsSsize_t(PySequence_Fast_GET_ITEM(seq, i));
        if (colmap[i] == -1 && PyErr_Occurred()) goto done;
        if (colmap[i] >= nout) { PyErr_SetString(PyExc_ValueError, "colmap index out of range"); goto done; }
        if (colmap[i] >= 0) last_needed = i;
    }
    double *values = (double *)out.buf;
    int64_t *line_of = (int64_t *)lines.buf;
    Py_ssize_t capacity = out.len / (Py_ssize_t)sizeof(double) / (nout ? nout : 1);
    if (lines.len / (Py_ssize_t)sizeof(int64_t) < capacity) capacity = lines.len / (Py_ssize_t)sizeof(int64_t);
    const char *p = PyBytes_AS_STRING(data), *stop = p + PyBytes_GET_SIZE(data);
    const double empty = empty_value();
    Py_ssize_t rows = 0, skipped = 0;
    int64_t line = -1;
    /* the first bad line, kept as plain C values until the GIL is held again */
    int bad_reason = -1, too_small = 0;
    int64_t bad_line = 0;
    Py_ssize_t bad_field = 0;
    const char *bad_token = NULL, *bad_token_end = NULL;
    PyThreadState *unlocked = PyEval_SaveThread(); /* pure C from here; parse_number's rare fallback relocks */
    while (p < stop) {
        const char *eol = memchr(p, '\n', (size_t)(stop - p));
        if (!eol) eol = stop;
        line++;
        const char *q = p, *line_end = eol;
        p = eol + 1;
        if (line_end - q > max_line) { /* never skipped: the limit protects memory, not a row's content */
            bad_reason = 3; bad_line = line; bad_field = 0; bad_token = bad_token_end = q;
            rows = 0;
            break;
        }
        while (q < line_end && is_blank(*q)) q++;
        while (line_end > q && is_blank(line_end[-1])) line_end--;
        if (q == line_end || *q == '#') continue;
        if (rows >= capacity) { too_small = 1; break; }
        double *row = values + rows * nout;
        for (Py_ssize_t j = 0; j < nout; j++) row[j] = empty;
        Py_ssize_t field = 0;
        int reason = -1;
        const char *bad_start = q, *bad_end = q;
        for (;;) {
            const char *f = q, *fend;
            int converted = 0;
            if (delim == ' ') {
                while (q < line_end && *q != ' ' && *q != '\t') q++;
                fend = q;
                while (q < line_end && (*q == ' ' || *q == '\t')) q++;
            } else {
                while (f < line_end && is_blank(*f)) f++;
                if (f < line_end && *f == '"') { /* quoted: a delimiter inside does not split; "" is a quote */
                    q = ++f;
                    while (q < line_end && !(*q == '"' && !(q + 1 < line_end && q[1] == '"'))) q += (*q == '"') ? 2 : 1;
                    fend = q;
                    while (q < line_end && *q != delim) q++;
                } else {
                    Py_ssize_t column = field < nfields ? colmap[field] : -1;
                    const char *stop;
                    if (column >= 0 && scan_number(f, line_end, &row[column], delim != ',', &stop) == 0 &&
                        (stop == line_end || *stop == delim)) {
                        q = fend = stop; /* the usual field, a number up to the delimiter: read in one pass */
                        converted = 1;
                    } else {
                        q = f;
                        while (q < line_end && *q != delim) q++;
                        fend = q;
                        while (fend > f && is_blank(fend[-1])) fend--;
                    }
                }
            }
            if (field < nfields) {
                Py_ssize_t column = colmap[field];
                if (column >= 0 && fend > f) {
                    if (!converted && parse_number(f, fend, &row[column], delim != ',', &unlocked) != 0) {
                        reason = 0; bad_start = f; bad_end = fend; break;
                    }
                    if (isinf(row[column])) { reason = 4; bad_start = f; bad_end = fend; break; }
                }
            } else if (fend > f) {
                reason = 2; bad_start = f; bad_end = fend; break;
            }
            field++;
            if (q >= line_end) break;
            if (delim != ' ') q++; /* past the delimiter */
        }
        if (reason < 0 && field <= last_needed) { reason = 1; bad_start = bad_end = line_end; }
        if (reason >= 0) {
            if (bad_reason < 0) {
                bad_reason = reason; bad_line = line; bad_field = field; bad_token = bad_start; bad_token_end = bad_end;
            }
            if (!skip_bad) break;
            skipped++;
            continue;
        }
        line_of[rows] = line;
        rows++;
    }
    PyEval_RestoreThread(unlocked);
    if (too_small) { PyErr_SetString(PyExc_ValueError, "output buffer too small"); goto done; }
    if (bad_reason >= 0) {
        first_bad = Py_BuildValue("(Lny#i)", (long long)bad_line, bad_field, bad_token,
                                  (Py_ssize_t)(bad_token_end - bad_token), bad_reason);
        if (!first_bad) goto done;
    }
    result = Py_BuildValue("(nnO)", rows, skipped, first_bad ? first_bad : Py_None);
done:
    Py_XDECREF(first_bad);
    Py_XDECREF(seq);
    PyMem_Free(colmap);
    PyBuffer_Release(&out);
    PyBuffer_Release(&lines);
    return result;
}

/* ---------------------------------------------------------------- formatting */

static char DIGIT_PAIRS[200];

/* Decimal digits of v (no sign), two at a time. */
static char *put_uint(char *o, uint64_t v) {
    char tmp[24];
    char *t = tmp + sizeof tmp;
    while (v >= 100) {
        unsigned r = (unsigned)(v % 100);
        v /= 100;
        t -= 2;
        memcpy(t, DIGIT_PAIRS + 2 * r, 2);
    }
    if (v >= 10) { t -= 2; memcpy(t, DIGIT_PAIRS + 2 * v, 2); } else *--t = (char)('0' + v);
    size_t n = (size_t)(tmp + sizeof tmp - t);
    memcpy(o, t, n);
    return o + n;
}

static long double NP10[28]; /* 10^-i, rounded: only for estimates and half gaps */
static uint64_t U10[20];

/* x rounded to the nearest integer (|x| < 2^63), without a libm call or an FPU control-word switch. */
static inline int64_t round_to_int(long double x) {
#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
    int64_t r;
    __asm__("fistpll %0" : "=m"(r) : "t"(x) : "st");
    return r;
#else
    return llrintl(x);
#endif
}

/* The shortest of 15/16/17 significant digits of ax > 0 that reads back to ax: ax ~ m * 10^(e - P + 1).
 * scaled = ax * 10^k (k = 16 - e) is known to 2^-64 relative, i.e. to 0.006 units of the 17th digit, so a
 * candidate c (in those units) reads back iff |c - scaled| is below half the gap to the neighbouring
 * double, with a 1/32 margin that covers that error (no divisions needed). */
static int shortest_digits(double ax, uint64_t *m_out, int *P_out, int *e_out) {
    if (!EXTENDED) return -1;
    uint64_t bits;
    memcpy(&bits, &ax, sizeof bits);
    int e2 = (int)((bits >> 52) & 0x7ff) - 1022;        /* ax = f * 2^e2 with f in [0.5, 1) */
    int e = ((e2 - 1) * 78913) >> 18;                   /* floor((e2 - 1) * log10(2)) */
    long double scaled = 0;
    uint64_t m17 = 0;
    int k = 0, settled = 0;
    for (int attempt = 0; attempt < 3 && !settled; attempt++) {
        k = 16 - e;
        if (k > 27 || k < -27) return -1;
        scaled = k >= 0 ? (long double)ax * P10[k] : (long double)ax * NP10[-k];
        if (scaled >= P10[17] - 0.5L) e++;
        else if (scaled < P10[16] - 0.5L) e--;
        else settled = 1;
    }
    if (!settled) return -1;
    if (k < 0) scaled = (long double)ax / P10[-k]; /* exact scaling for big values */
    m17 = (uint64_t)round_to_int(scaled);
    long double gap_up = half_gap(ax, 2.0L * ax) * (k >= 0 ? P10[k] : NP10[-k]) * (31.0L / 32);
    long double gap_down = (bits & 0xfffffffffffffULL) ? gap_up : gap_up / 2; /* power of two: closer below */
    uint64_t candidates[2] = {(m17 + 50) / 100, (m17 + 5) / 10};
    for (int i = 0; i < 2; i++) {
        long double c = (long double)candidates[i] * (i == 0 ? 100.0L : 10.0L);
        long double d = c - scaled;
        if (d >= 0 ? d < gap_up : -d < gap_down) {
            uint64_t m = candidates[i];
            int P = 15 + i;
            *e_out = e;
            if (m >= U10[P]) { m /= 10; *e_out = e + 1; } /* rounded up to 10^P */
            *m_out = m; *P_out = P;
            return 0;
        }
    }
    *m_out = m17; *P_out = 17; *e_out = e;
    return 0;
}

/* ``*unlocked``: the saved thread state while the GIL is released (NULL: held). */
static char *put_shortest(char *o, double x, PyThreadState **unlocked) {
    if (x == 0.0) { *o++ = '0'; return o; }
    if (!isfinite(x)) {
        if (x < 0) *o++ = '-';
        memcpy(o, "inf", 3);
        return o + 3;
    }
    double ax = fabs(x);
    uint64_t m;
    int P, e;
    if (shortest_digits(ax, &m, &P, &e) != 0) {
        if (*unlocked) PyEval_RestoreThread(*unlocked); /* CPython's conversion needs the GIL */
        char *s = PyOS_double_to_string(x, 'r', 0, 0, NULL);
        size_t n = s ? strlen(s) : 0;
        if (s) memcpy(o, s, n);
        PyMem_Free(s);
        if (*unlocked) *unlocked = PyEval_SaveThread();
        return s ? o + n : NULL;
    }
    while (m % 10 == 0 && m) m /= 10;
    char digits[24];
    int nd = (int)(put_uint(digits, m) - digits);
    if (x < 0) *o++ = '-';
    if (e >= 0 && e < 17) {
        if (nd <= e + 1) {
            memcpy(o, digits, nd); o += nd;
            for (int i = nd; i <= e; i++) *o++ = '0';
        } else {
            memcpy(o, digits, e + 1); o += e + 1;
            *o++ = '.';
            memcpy(o, digits + e + 1, nd - e - 1); o += nd - e - 1;
        }
    } else if (e < 0 && e >= -5) {
        *o++ = '0'; *o++ = '.';
        for (int i = -1; i > e; i--) *o++ = '0';
        memcpy(o, digits, nd); o += nd;
    } else {
        *o++ = digits[0];
        if (nd > 1) { *o++ = '.'; memcpy(o, digits + 1, nd - 1); o += nd - 1; }
        *o++ = 'e';
        if (e < 0) { *o++ = '-'; e = -e; }
        if (e < 10) *o++ = '0';
        o = put_uint(o, (uint64_t)e);
    }
    return o;
}

/* ``width`` decimal digits of v, zero-padded, written two at a time from the right. */
static void put_padded(char *o, uint32_t v, int width) {
    char *t = o + width;
    while (t - o >= 2) {
        unsigned r = v % 100;
        v /= 100;
        t -= 2;
        memcpy(t, DIGIT_PAIRS + 2 * r, 2);
    }
    if (t > o) *--t = (char)('0' + v % 10);
}

/* Fixed point with ``decimals`` (<= 9) decimals, trailing zeros dropped; |x| >= 1e9 falls back. */
static char *put_fixed(char *o, double x, int decimals, PyThreadState **unlocked) {
    double ax = fabs(x);
    if (!(ax < 1e9) || decimals > 9 || decimals < 0) return put_shortest(o, x, unlocked);
    uint64_t m = (uint64_t)(ax * POW10D[decimals] + 0.5);
    if (m == 0) { *o++ = '0'; return o; }
    if (x < 0) *o++ = '-';
    uint64_t ip;
    uint32_t frac;
    switch (decimals) { /* constant divisors compile to multiplications */
    case 9: ip = m / 1000000000u; frac = (uint32_t)(m % 1000000000u); break;
    case 6: ip = m / 1000000u; frac = (uint32_t)(m % 1000000u); break;
    default: {
        uint64_t unit = (uint64_t)POW10D[decimals];
        ip = m / unit; frac = (uint32_t)(m % unit);
    }
    }
    if (ip < 10) *o++ = (char)('0' + ip); else o = put_uint(o, ip);
    if (frac) {
        *o++ = '.';
        put_padded(o, frac, decimals);
        o += decimals;
        while (o[-1] == '0') o--;
    }
    return o;
}

#define MAX_FIELD 40

static PyObject *format_rows(PyObject *self, PyObject *args) {
    Py_buffer values;
    Py_ssize_t ncols;
    PyObject *specs_obj;
    int delim = ',';
    PyObject *out_obj = Py_None;
    if (!PyArg_ParseTuple(args, "y*nO|iO", &values, &ncols, &specs_obj, &delim, &out_obj)) return NULL;
    PyObject *result = NULL;
    Py_buffer out = {0};
    int *specs = NULL;
    PyObject *seq = PySequence_Fast(specs_obj, "specs must be a sequence");
    if (!seq) goto done;
    if (ncols <= 0 || PySequence_Fast_GET_SIZE(seq) != ncols) {
        PyErr_SetString(PyExc_ValueError, "need one spec per column");
        goto done;
    }
    specs = PyMem_Malloc(sizeof(int) * ncols);
    if (!specs) { PyErr_NoMemory(); goto done; }
    for (Py_ssize_t j = 0; j < ncols; j++) {
        specs[j] = (int)PyLong_AsLong(PySequence_Fast_GET_ITEM(seq, j));
        if (specs[j] == -1 && PyErr_Occurred()) goto done;
    }
    Py_ssize_t count = values.len / (Py_ssize_t)sizeof(double);
    Py_ssize_t rows = count / ncols;
    const double *v = (const double *)values.buf;
    Py_ssize_t size = rows * ncols * (MAX_FIELD + 1) + 1;
    char *start;
    if (out_obj != Py_None) {
        if (PyObject_GetBuffer(out_obj, &out, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) goto done;
        if (out.len < size) {
            PyErr_Format(PyExc_ValueError, "out: %zd bytes, need %zd", out.len, size);
            goto done;
        }
        start = out.buf;
    } else {
        result = PyBytes_FromStringAndSize(NULL, size);
        if (!result) goto done;
        start = PyBytes_AS_STRING(result);
    }
    char *o = start;
    PyThreadState *unlocked = PyEval_SaveThread(); /* pure C from here; put_shortest's rare fallback relocks */
    for (Py_ssize_t i = 0; i < rows && o; i++) {
        for (Py_ssize_t j = 0; j < ncols; j++) {
            double x = v[i * ncols + j];
            if (j) *o++ = (char)delim;
            if (isnan(x)) {
                uint64_t bits;
                memcpy(&bits, &x, sizeof bits);
                if (bits != EMPTY_BITS) { memcpy(o, "nan", 3); o += 3; }
                continue;
            }
            o = specs[j] < 0 ? put_shortest(o, x, &unlocked) : put_fixed(o, x, specs[j], &unlocked);
            if (!o) break;
        }
        if (o) *o++ = '\n';
    }
    PyEval_RestoreThread(unlocked);
    if (!o) { Py_CLEAR(result); goto done; }
    if (out.obj)
        result = PyLong_FromSsize_t(o - start);
    else
        _PyBytes_Resize(&result, o - start);
done:
    if (out.obj) PyBuffer_Release(&out);
    Py_XDECREF(seq);
    PyMem_Free(specs);
    PyBuffer_Release(&values);
    return result;
}

static PyMethodDef methods[] = {
    {"parse", parse, METH_VARARGS, "Parse complete CSV lines into a float64 buffer (see module docs)."},
    {"format_rows", format_rows, METH_VARARGS, "Format a float64 buffer as CSV lines (see module docs)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_csvformat",
                                    "Fast CSV number parsing and formatting (see the C source header).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__csvformat(void) {
    P10[0] = 1.0L;
    for (int i = 1; i < 28; i++) P10[i] = P10[i - 1] * 10.0L;
    for (int i = 0; i < 28; i++) NP10[i] = 1.0L / P10[i];
    U10[0] = 1;
    for (int i = 1; i < 20; i++) U10[i] = U10[i - 1] * 10;
    POW10D[0] = 1.0;
    for (int i = 1; i < 23; i++) POW10D[i] = POW10D[i - 1] * 10.0;
    for (int i = 0; i < 100; i++) { DIGIT_PAIRS[2 * i] = (char)('0' + i / 10); DIGIT_PAIRS[2 * i + 1] = (char)('0' + i % 10); }
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddIntConstant(m, "MAX_FIELD", MAX_FIELD) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
