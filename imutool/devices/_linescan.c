/* Text lines from a serial device, scanned in bulk for imutool.devices.text (CPython buffer protocol).
 *
 * scan(data, prefix, crlf, info, values, forms) -> (lines, consumed)
 *     Splits the complete lines of ``data`` (ended by CR or LF; blank lines skipped) and fills, per line i,
 *     the int64 buffer ``info`` (rows x 5: start, end, field count, status, checksum) and, for a line of
 *     bare numbers, the float64 buffer ``values`` and the int8 buffer ``forms`` (rows x MAX_FIELDS each).
 *     ``start``/``end`` delimit the text after ``prefix`` and before a checksum. ``consumed`` is the offset
 *     after the last complete line. ``info`` must have a row for every CR and LF in ``data``.
 *     ``crlf``: the stream ends its lines with CR LF, so a control byte right after a CR is its damaged LF
 *     and is dropped (else it would spoil the next, intact, line).
 *
 *     status: 0 numbers, 1 other text (a header, banner or label:value line: for Python to read),
 *             2 not text (a byte >= 0x80 or a control character other than tab), 3 empty field (two
 *             separators other than spaces in a row, or one before the first field), 4 too many fields,
 *             5 bad checksum, 6 no prefix (``prefix`` given and the line does not start with it).
 *     checksum: 1 when the line ends with a correct NMEA-style ``*hh`` (XOR of the bytes after an optional
 *             leading '$' up to the '*', two hex digits), else 0; a line whose third-last character is
 *             '*' without two hex digits after it, or whose digits disagree, has status 5.
 *     forms:  the numeric form of each field: -1 an integer, d >= 0 a decimal point and d decimals,
 *             FORM_EXPONENT a number with an exponent.
 *
 * Separators are ',', ';', tab and spaces; a run of them may hold any number of spaces and at most one of
 * the others, and one trailing separator is allowed ("1,2,3," as Arduino loops print it). A number is
 * [+-]digits[.digits][(e|E)[+-]digits] with at least one digit before the exponent.
 * Exactness: up to 15 significant digits and 22 decimals the value is the mantissa divided by an exact
 * power of ten (one correctly rounded operation); anything longer goes through CPython's correctly
 * rounded PyOS_string_to_double, so every value equals Python's float() of the token.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define MAX_FIELDS 32
#define FORM_EXPONENT 120
#define INFO_COLUMNS 5

enum { NUMBERS = 0, TEXT = 1, NOT_TEXT = 2, EMPTY_FIELD = 3, TOO_MANY = 4, BAD_CHECKSUM = 5, NO_PREFIX = 6 };

static double POW10[23];

static int is_separator(unsigned char c) { return c == ',' || c == ';' || c == '\t' || c == ' '; }
static int is_digit(unsigned char c) { return c >= '0' && c <= '9'; }

static int hex_value(unsigned char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    return -1;
}

/* One number token [p, q): its value and form; 0 when it is not a number. */
static int number(const unsigned char *p, const unsigned char *q, double *value, int8_t *form) {
    const unsigned char *s = p;
    int negative = 0, digits = 0, decimals = -1, exponent = 0;
    uint64_t mantissa = 0;
    if (s < q && (*s == '+' || *s == '-')) negative = *s++ == '-';
    for (; s < q && is_digit(*s); s++, digits++) mantissa = mantissa * 10 + (uint64_t)(*s - '0');
    if (s < q && *s == '.') {
        decimals = 0;
        for (s++; s < q && is_digit(*s); s++, digits++, decimals++) mantissa = mantissa * 10 + (uint64_t)(*s - '0');
    }
    if (digits == 0) return 0;
    if (s < q && (*s == 'e' || *s == 'E')) {
        const unsigned char *e = s + 1;
        if (e < q && (*e == '+' || *e == '-')) e++;
        if (e >= q || !is_digit(*e)) return 0;
        while (e < q && is_digit(*e)) e++;
        s = e;
        exponent = 1;
    }
    if (s != q) return 0;
    *form = exponent ? FORM_EXPONENT : (int8_t)(decimals < 0 ? -1 : (decimals > 100 ? 100 : decimals));
    if (!exponent && digits <= 15 && decimals <= 22) {
        double v = (double)mantissa;
        if (decimals > 0) v /= POW10[decimals];
        *value = negative ? -v : v;
        return 1;
    }
    char text[512];
    size_t n = (size_t)(q - p);
    if (n >= sizeof text) return 0;
    memcpy(text, p, n);
    text[n] = 0;
    *value = PyOS_string_to_double(text, NULL, NULL);   /* no overflow exception: +-inf */
    if (*value == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    return 1;
}

/* The fields of the text [p, q): status NUMBERS, TEXT, EMPTY_FIELD or TOO_MANY, and the field count. */
static int fields(const unsigned char *p, const unsigned char *q, double *values, int8_t *forms, int64_t *count) {
    int n = 0, status = NUMBERS;
    const unsigned char *s = p;
    while (s < q) {
        int hard = 0;                               /* separators other than spaces in this run */
        const unsigned char *run = s;
        while (s < q && is_separator(*s)) hard += *s++ != ' ';
        if (hard > 1 || (hard == 1 && run == p)) status = status == NUMBERS ? EMPTY_FIELD : status;
        if (s >= q) break;
        const unsigned char *token = s;
        while (s < q && !is_separator(*s)) s++;
        if (n == MAX_FIELDS) { *count = n; return TOO_MANY; }
        if (!number(token, s, &values[n], &forms[n])) status = TEXT;
        n++;
    }
    *count = n;
    return status;
}

/* The checksum of the line [p, q): 0 none, 1 correct, -1 bad; *q_text is where the text before it ends. */
static int checksum(const unsigned char *p, const unsigned char *q, const unsigned char **q_text) {
    *q_text = q;
    if (q - p < 3 || q[-3] != '*') return 0;
    int hi = hex_value(q[-2]), lo = hex_value(q[-1]);
    *q_text = q - 3;
    if (hi < 0 || lo < 0) return -1;
    unsigned char sum = 0;
    for (const unsigned char *s = p + (*p == '$'); s < q - 3; s++) sum ^= *s;
    return sum == (hi << 4 | lo) ? 1 : -1;
}

static int line(const unsigned char *p, const unsigned char *q, const unsigned char *base, const char *prefix,
                Py_ssize_t nprefix, int64_t *info, double *values, int8_t *forms) {
    for (const unsigned char *s = p; s < q; s++)
        if (*s >= 0x80 || (*s < 0x20 && *s != '\t')) { info[3] = NOT_TEXT; return 0; }
    while (p < q && (*p == ' ' || *p == '\t')) p++;
    while (q > p && (q[-1] == ' ' || q[-1] == '\t')) q--;
    const unsigned char *end;
    int sum = checksum(p, q, &end);
    info[4] = sum == 1;
    if (nprefix) {
        if (end - p < nprefix || memcmp(p, prefix, (size_t)nprefix) != 0) { info[3] = NO_PREFIX; return 0; }
        p += nprefix;
        for (int hard = 0; p < end && is_separator(*p); p++)     /* "IMU,1,2": one separator after it */
            if (*p != ' ' && hard++) break;
    }
    info[0] = p - base;
    info[1] = end - base;
    if (sum < 0) { info[3] = BAD_CHECKSUM; return 0; }
    info[3] = fields(p, end, values, forms, &info[2]);
    return 0;
}

static PyObject *scan(PyObject *self, PyObject *args) {
    Py_buffer data, prefix, info, values, forms;
    int crlf;
    if (!PyArg_ParseTuple(args, "y*y*pw*w*w*", &data, &prefix, &crlf, &info, &values, &forms)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t rows = info.len / (Py_ssize_t)(INFO_COLUMNS * sizeof(int64_t));
    if (values.len < rows * MAX_FIELDS * (Py_ssize_t)sizeof(double) || forms.len < rows * MAX_FIELDS) {
        PyErr_SetString(PyExc_ValueError, "values/forms buffers smaller than info");
        goto done;
    }
    const unsigned char *base = data.buf, *s = base, *stop = base + data.len;
    Py_ssize_t n = 0, consumed = 0;
    while (s < stop) {
        if (crlf && s > base && s[-1] == '\r' && s < stop && *s != '\n' && *s != '\r' && *s != '\t'
            && (*s < 0x20 || *s >= 0x80))
            s++;                                    /* the LF of "\r\n", damaged */
        const unsigned char *e = s;
        while (e < stop && *e != '\n' && *e != '\r') e++;
        if (e >= stop) break;                       /* an unfinished line: left for the next call */
        if (e > s) {
            if (n >= rows) { PyErr_SetString(PyExc_ValueError, "info has too few rows"); goto done; }
            int64_t *row = (int64_t *)info.buf + n * INFO_COLUMNS;
            memset(row, 0, INFO_COLUMNS * sizeof(int64_t));
            row[0] = s - base;
            row[1] = e - base;
            line(s, e, base, prefix.buf, prefix.len, row, (double *)values.buf + n * MAX_FIELDS,
                 (int8_t *)forms.buf + n * MAX_FIELDS);
            n++;
        }
        s = e + 1;
        consumed = s - base;
    }
    result = Py_BuildValue("nn", n, consumed);
done:
    PyBuffer_Release(&data);
    PyBuffer_Release(&prefix);
    PyBuffer_Release(&info);
    PyBuffer_Release(&values);
    PyBuffer_Release(&forms);
    return result;
}

static PyMethodDef methods[] = {
    {"scan", scan, METH_VARARGS, "scan(data, prefix, crlf, info, values, forms) -> (lines, consumed)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_linescan", NULL, -1, methods};

PyMODINIT_FUNC PyInit__linescan(void) {
    POW10[0] = 1.0;
    for (int k = 1; k < 23; k++) POW10[k] = POW10[k - 1] * 10.0;
    PyObject *m = PyModule_Create(&module);
    if (m) {
        PyModule_AddIntConstant(m, "MAX_FIELDS", MAX_FIELDS);
        PyModule_AddIntConstant(m, "FORM_EXPONENT", FORM_EXPONENT);
    }
    return m;
}
