/* A bzip2 decompressor for the chunks of ROS 1 bags (imutool.formats.rosbag), faster than libbz2 on them.
 *
 * decompress(data, size) -> bytes | None
 *     The bzip2 stream(s) in ``data`` (any buffer) decompressed, expected to give ``size`` bytes (the
 *     chunk header's size). None when this decoder does not take the stream (randomised blocks, a size
 *     other than ``size`` or above 256 times the data, a CRC or any other check failing, bytes after the
 *     last stream): the caller then asks Python's bz2 module, which decodes it or says what is wrong.
 *     The GIL is released.
 *
 * The format (Seward's bzip2 1.0): "BZh" + block size digit, then blocks (48-bit magic 0x314159265359,
 * CRC, origPtr, the used-byte map, 2-6 Huffman tables and their selectors every 50 symbols, the symbols:
 * RUNA/RUNB zero runs in bijective base 2 and move-to-front indexes, ending at EOB), the end magic
 * 0x177245385090 and the combined CRC. A block undoes, in order: Huffman, move-to-front, the
 * Burrows-Wheeler transform, the run-length step (4 equal bytes then a repeat count).
 *
 * Where the time goes: the inverse BWT follows a chain of n dependent loads at random places of an n-entry
 * table (3.6 MB for 900 k blocks), one cache miss after the other. The chain is one cycle through every
 * entry (or, when the block is a string repeated, one of several cycles, gone round repeatedly), so it is
 * cut here at seed entries and the pieces are walked LANES at a time, interleaved, so that their misses
 * overlap; the pieces are then put in chain order.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAX_CODE_LEN 20
#define FAST_BITS 10
#define GROUP_SIZE 50
#define MAX_GROUPS 6
#define MAX_ALPHA 258
#define MAX_SELECTORS 32768
#define SEED_FLAG 0x80000000u
#define NEXT_MASK 0x007FFFFFu      /* next index: 23 bits after the byte (blocks < 2^20 entries) */
#define LANES 16
#define PAGE 1024
#define SEED_SPACING 4096   /* chain entries per seed, on average */

/* ---- bits, most significant first ---- */

typedef struct {
    const uint8_t *data;
    Py_ssize_t len, pos;           /* next byte to load */
    uint64_t buf;                  /* the low ``count`` bits are the next ones, the highest first */
    int count;
    Py_ssize_t past;               /* zero bytes loaded past the end */
} Bits;

static inline void refill(Bits *b) {      /* called with count < 32 */
    if (b->pos + 8 <= b->len) {                         /* whole bytes up to 56-63 bits, at once */
        const uint8_t *p = b->data + b->pos;
        uint64_t word = (uint64_t)p[0] << 56 | (uint64_t)p[1] << 48 | (uint64_t)p[2] << 40 | (uint64_t)p[3] << 32
                        | (uint64_t)p[4] << 24 | (uint64_t)p[5] << 16 | (uint64_t)p[6] << 8 | p[7];
        int bytes = (63 - b->count) >> 3;
        b->buf = (b->buf << (bytes * 8)) | (word >> (64 - bytes * 8));
        b->pos += bytes;
        b->count += bytes * 8;
        return;
    }
    while (b->count <= 56) {
        uint8_t byte = 0;
        if (b->pos < b->len) byte = b->data[b->pos++]; else b->past++;
        b->buf = (b->buf << 8) | byte;
        b->count += 8;
    }
}

static inline uint32_t peek(Bits *b, int n) {           /* n <= 32, count >= n */
    return (uint32_t)(b->buf >> (b->count - n)) & (uint32_t)((1ull << n) - 1);
}

static inline uint32_t take(Bits *b, int n) {
    if (b->count < n) refill(b);
    uint32_t v = peek(b, n);
    b->count -= n;
    return v;
}

static inline int overrun(const Bits *b) { return b->past * 8 > b->count; }   /* read beyond the data */

/* ---- canonical Huffman tables ---- */

typedef struct {
    uint16_t fast[1 << FAST_BITS];   /* length << 9 | symbol for codes up to FAST_BITS long; 0: longer */
    int32_t first[MAX_CODE_LEN + 2], count[MAX_CODE_LEN + 2], offset[MAX_CODE_LEN + 2];
    uint16_t symbols[MAX_ALPHA];     /* by length, then by symbol */
    int max_len;
} Huffman;

/* Tables for code lengths ``len`` (1-20) of ``alpha`` symbols; codes are assigned shortest first, in symbol
 * order within a length. 0 when the lengths over-fill the code space. */
static int build_huffman(Huffman *h, const uint8_t *len, int alpha) {
    memset(h->count, 0, sizeof h->count);
    for (int s = 0; s < alpha; s++) h->count[len[s]]++;
    int code = 0, index = 0;
    h->max_len = 0;
    for (int l = 1; l <= MAX_CODE_LEN; l++) {
        h->first[l] = code;
        h->offset[l] = index;
        code += h->count[l];
        index += h->count[l];
        if (code > (1 << l)) return 0;
        if (h->count[l]) h->max_len = l;
        code <<= 1;
    }
    int next[MAX_CODE_LEN + 2];
    memcpy(next, h->offset, sizeof next);
    for (int s = 0; s < alpha; s++) h->symbols[next[len[s]]++] = (uint16_t)s;
    memset(h->fast, 0, sizeof h->fast);
    for (int l = 1; l <= FAST_BITS && l <= h->max_len; l++)
        for (int i = 0; i < h->count[l]; i++) {
            int c = h->first[l] + i, shift = FAST_BITS - l;
            uint16_t entry = (uint16_t)(l << 9 | h->symbols[h->offset[l] + i]);
            for (int k = 0; k < (1 << shift); k++) h->fast[(c << shift) | k] = entry;
        }
    return 1;
}

/* The next symbol, or -1 for a bit pattern that is no code. */
static inline int decode_symbol(Bits *b, const Huffman *h) {
    if (b->count < MAX_CODE_LEN) refill(b);
    uint16_t entry = h->fast[peek(b, FAST_BITS)];
    if (entry) {
        b->count -= entry >> 9;
        return entry & 0x1FF;
    }
    uint32_t bits = peek(b, MAX_CODE_LEN);
    for (int l = FAST_BITS + 1; l <= h->max_len; l++) {
        int32_t c = (int32_t)(bits >> (MAX_CODE_LEN - l)) - h->first[l];
        if (c >= 0 && c < h->count[l]) {
            b->count -= l;
            return h->symbols[h->offset[l] + c];
        }
    }
    return -1;
}

/* ---- CRC-32 of bzip2 (polynomial 0x04C11DB7, most significant bit first), eight bytes a step ---- */

static uint32_t crc_table[8][256];      /* [t][b]: the CRC step of byte b followed by t zero bytes */

static void make_crc_tables(void) {
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t c = i << 24;
        for (int k = 0; k < 8; k++) c = (c << 1) ^ ((c & 0x80000000u) ? 0x04C11DB7u : 0);
        crc_table[0][i] = c;
    }
    for (int t = 1; t < 8; t++)
        for (int i = 0; i < 256; i++)
            crc_table[t][i] = (crc_table[t - 1][i] << 8) ^ crc_table[0][crc_table[t - 1][i] >> 24];
}

static uint32_t crc_update(uint32_t crc, const uint8_t *p, size_t n) {
    for (; n >= 8; n -= 8, p += 8) {
        uint32_t hi = crc ^ ((uint32_t)p[0] << 24 | (uint32_t)p[1] << 16 | (uint32_t)p[2] << 8 | p[3]);
        crc = crc_table[7][hi >> 24] ^ crc_table[6][(hi >> 16) & 0xFF] ^ crc_table[5][(hi >> 8) & 0xFF]
              ^ crc_table[4][hi & 0xFF] ^ crc_table[3][p[4]] ^ crc_table[2][p[5]] ^ crc_table[1][p[6]]
              ^ crc_table[0][p[7]];
    }
    for (; n; n--, p++) crc = (crc << 8) ^ crc_table[0][(crc >> 24) ^ *p];
    return crc;
}

/* ---- one block ---- */

typedef struct {
    uint8_t *block;          /* the block's bytes: after move-to-front, then after the inverse BWT */
    uint32_t *tt;            /* the inverse BWT's table: a byte in the low 8 bits, the next index above */
    uint8_t *pages;          /* the pieces of the chain, PAGE bytes a page */
    int32_t *page_next;
    int32_t max_block, max_pages;
    uint8_t selectors[MAX_SELECTORS];
    Huffman tables[MAX_GROUPS];
} Work;

/* Huffman + move-to-front: the block's bytes into work->block; their count, or -1. */
static int32_t read_symbols(Bits *b, Work *w, int32_t *orig_ptr, uint32_t counts[256]) {
    *orig_ptr = (int32_t)take(b, 24);
    uint8_t byte_of[256];
    int used = 0;
    uint32_t ranges = take(b, 16);
    for (int i = 0; i < 16; i++)
        if (ranges & (0x8000u >> i)) {
            uint32_t bits = take(b, 16);
            for (int j = 0; j < 16; j++)
                if (bits & (0x8000u >> j)) byte_of[used++] = (uint8_t)(i * 16 + j);
        }
    if (!used) return -1;
    int alpha = used + 2, groups = (int)take(b, 3), n_selectors = (int)take(b, 15);
    if (groups < 2 || groups > MAX_GROUPS || n_selectors < 1) return -1;
    uint8_t order[MAX_GROUPS];
    for (int g = 0; g < groups; g++) order[g] = (uint8_t)g;
    for (int i = 0; i < n_selectors; i++) {
        int j = 0;
        while (take(b, 1)) if (++j >= groups) return -1;
        uint8_t g = order[j];
        memmove(order + 1, order, (size_t)j);
        order[0] = g;
        w->selectors[i] = g;
    }
    for (int g = 0; g < groups; g++) {
        uint8_t len[MAX_ALPHA];
        int current = (int)take(b, 5);
        for (int s = 0; s < alpha; s++) {
            for (;;) {
                if (current < 1 || current > MAX_CODE_LEN) return -1;
                if (!take(b, 1)) break;
                current += take(b, 1) ? -1 : 1;
            }
            len[s] = (uint8_t)current;
        }
        if (!build_huffman(&w->tables[g], len, alpha)) return -1;
    }
    if (overrun(b)) return -1;
    uint8_t mtf[256];
    for (int i = 0; i < 256; i++) mtf[i] = (uint8_t)i;
    memset(counts, 0, 256 * sizeof counts[0]);
    int32_t n = 0, max = w->max_block;
    int eob = alpha - 1, group = 0, left = 0;
    const Huffman *h = NULL;
    uint32_t run = 0, weight = 1;
    for (;;) {
        if (!left) {
            if (group >= n_selectors) return -1;
            h = &w->tables[w->selectors[group++]];
            left = GROUP_SIZE;
        }
        left--;
        int s = decode_symbol(b, h);
        if (s < 0) return -1;
        if (s <= 1) {                                   /* RUNA (1) / RUNB (2) times the weight */
            if (weight > (1u << 21)) return -1;
            run += weight << s;
            weight <<= 1;
            continue;
        }
        if (run) {                                      /* the run of the front byte ends */
            if (run > (uint32_t)(max - n)) return -1;
            uint8_t byte = byte_of[mtf[0]];
            counts[byte] += run;
            memset(w->block + n, byte, run);
            n += (int32_t)run;
            run = 0;
            weight = 1;
        }
        if (s == eob) break;
        if (n >= max) return -1;
        int index = s - 1;
        uint8_t value = mtf[index];
        if (index < 16) for (int k = index; k > 0; k--) mtf[k] = mtf[k - 1];     /* short moves inline */
        else memmove(mtf + 1, mtf, (size_t)index);
        mtf[0] = value;
        uint8_t byte = byte_of[value];
        counts[byte]++;
        w->block[n++] = byte;
    }
    if (overrun(b) || *orig_ptr >= n) return -1;
    return n;
}

/* Where seed entry ``at`` is in ``seed`` (seed[0], then seed[1:count] ascending); -1 when it is none. */
static int32_t seed_index(const int32_t *seed, int32_t count, int32_t at) {
    if (seed[0] == at) return 0;
    int32_t lo = 1, hi = count - 1;
    while (lo <= hi) {
        int32_t mid = (lo + hi) / 2;
        if (seed[mid] == at) return mid;
        if (seed[mid] < at) lo = mid + 1; else hi = mid - 1;
    }
    return -1;
}

typedef struct {         /* a lane: the piece it walks, where it is in the chain and in its pages */
    int32_t piece, page, fill;
    uint32_t entry;      /* tt at the current place */
    int32_t at;
} Lane;

/* The inverse BWT of the n bytes of w->block, in place, the chain cut at seeds and walked LANES at once.
 * 0 when the chain's cycle does not divide the block (a damaged block). */
static int inverse_bwt(Work *w, int32_t n, int32_t orig_ptr, const uint32_t counts[256]) {
    uint32_t *tt = w->tt;
    uint32_t start[256], sum = 0;
    for (int c = 0; c < 256; c++) { start[c] = sum; sum += counts[c]; }
    const uint8_t *last = w->block;           /* the BWT's last column: tt[j] gets its byte j and the next index */
    for (int32_t i = 0; i < n; i++) {
        uint32_t j = start[last[i]]++;
        tt[j] = (uint32_t)i << 8 | last[j];
    }
    /* seeds: the chain's first entry, then evenly spread ones (in chain order they fall anywhere) */
    int32_t seeds = n / SEED_SPACING + 1, count = 0, ok = 1;
    int32_t *seed = malloc(sizeof(int32_t) * (size_t)seeds * 4);
    if (!seed) return 0;
    int32_t *piece_len = seed + seeds, *piece_page = piece_len + seeds, *piece_end = piece_page + seeds;
    seed[count++] = (int32_t)((tt[orig_ptr] >> 8) & NEXT_MASK);
    tt[seed[0]] |= SEED_FLAG;
    for (int32_t k = 1; k < seeds; k++) {
        int32_t i = (int32_t)((int64_t)k * n / seeds);
        if (!(tt[i] & SEED_FLAG)) { tt[i] |= SEED_FLAG; seed[count++] = i; }
    }
    /* lanes: each walks a piece from its seed until the next seed, into a chain of pages */
    Lane lane[LANES];
    int32_t next_piece = 0, pages_used = 0, active = 0;
    for (int l = 0; l < LANES; l++) lane[l].piece = -1;
    while (ok) {
        for (int l = 0; l < LANES && next_piece < count; l++) {
            if (lane[l].piece >= 0) continue;
            Lane *a = &lane[l];
            a->piece = next_piece++;
            piece_page[a->piece] = a->page = pages_used++;
            w->page_next[a->page] = -1;
            piece_len[a->piece] = 0;
            uint32_t v = tt[seed[a->piece]];                 /* the seed's own byte starts the piece */
            w->pages[(size_t)a->page * PAGE] = (uint8_t)v;
            a->fill = 1;
            a->at = (int32_t)((v >> 8) & NEXT_MASK);
            a->entry = tt[a->at];
            active++;
        }
        if (!active) break;
        for (int step = 0; step < 64 && ok; step++) {          /* the hot loop: the lanes' loads overlap */
            for (int l = 0; l < LANES; l++) {
                Lane *a = &lane[l];
                if (a->piece < 0) continue;
                uint32_t v = a->entry;
                if (v & SEED_FLAG) {                            /* the next seed: the piece ends here */
                    piece_len[a->piece] += a->fill;
                    piece_end[a->piece] = a->at;
                    a->piece = -1;
                    active--;
                    continue;
                }
                if (a->fill == PAGE) {
                    if (pages_used >= w->max_pages) { ok = 0; break; }
                    piece_len[a->piece] += PAGE;
                    w->page_next[a->page] = pages_used;
                    a->page = pages_used++;
                    w->page_next[a->page] = -1;
                    a->fill = 0;
                }
                w->pages[(size_t)a->page * PAGE + a->fill++] = (uint8_t)v;
                a->at = (int32_t)((v >> 8) & NEXT_MASK);
                a->entry = tt[a->at];
            }
        }
    }
    /* the pieces in chain order, from the first seed's, each piece's end seed starting the next, until the
     * chain is back at the first seed: after n entries, or sooner when the block repeats a shorter string
     * (the chain is then one of several cycles, and goes round it n / length times) */
    int64_t out = 0;
    int32_t s = 0;
    for (int32_t k = 0; ok && (k == 0 || s != 0); k++) {
        int64_t left = piece_len[s];
        if (k == count || out + left > n) { ok = 0; break; }
        for (int32_t p = piece_page[s]; left > 0; p = w->page_next[p]) {
            int64_t part = left < PAGE ? left : PAGE;
            memcpy(w->block + out, w->pages + (size_t)p * PAGE, (size_t)part);
            out += part;
            left -= part;
        }
        s = seed_index(seed, count, piece_end[s]);
        if (s < 0) ok = 0;
    }
    free(seed);
    if (!ok || n % out) return 0;
    for (int64_t done = out; done < n; done += out) memcpy(w->block + done, w->block, (size_t)out);
    return 1;
}

/* The run-length step undone: ``bwt`` (n bytes) to ``out`` (room for ``room``); bytes written, or -1. */
static Py_ssize_t undo_runs(const uint8_t *bwt, int32_t n, uint8_t *out, Py_ssize_t room) {
    Py_ssize_t o = 0;
    int32_t i = 0;
    int previous = -1, same = 0;
    while (i < n) {
        uint8_t c = bwt[i++];
        if (o >= room) return -1;
        out[o++] = c;
        same = (c == previous) ? same + 1 : 1;
        previous = c;
        if (same == 4) {
            if (i == n) break;
            uint8_t extra = bwt[i++];
            if (extra > room - o) return -1;
            memset(out + o, c, extra);
            o += extra;
            previous = -1;
            same = 0;
        }
    }
    return o;
}

static void free_work(Work *w) {
    if (!w) return;
    free(w->tt);
    free(w->block);
    free(w->pages);
    free(w->page_next);
    free(w);
}

/* Every stream in data[0:len] into out (size bytes); 1 when it is decoded and exactly fills it. */
static int decode_all(const uint8_t *data, Py_ssize_t len, uint8_t *out, Py_ssize_t size) {
    Bits b = {data, len, 0, 0, 0, 0};
    Work *w = NULL;
    Py_ssize_t o = 0;
    int ok = 0;
    int32_t block_max = 0;
    for (;;) {                                          /* one stream */
        if (b.count % 8) take(&b, b.count % 8);         /* streams start on a byte */
        if (take(&b, 8) != 'B' || take(&b, 8) != 'Z' || take(&b, 8) != 'h') goto done;
        int level = (int)take(&b, 8) - '0';
        if (level < 1 || level > 9) goto done;
        if (100000 * level > block_max) {
            block_max = 100000 * level;
            free_work(w);
            w = calloc(1, sizeof(Work));
            if (!w) goto done;
            w->max_block = block_max;
            w->max_pages = block_max / PAGE + block_max / SEED_SPACING + 3;
            w->tt = malloc(sizeof(uint32_t) * (size_t)block_max);
            w->block = malloc((size_t)block_max);
            w->pages = malloc((size_t)w->max_pages * PAGE);
            w->page_next = malloc(sizeof(int32_t) * (size_t)w->max_pages);
            if (!w->tt || !w->block || !w->pages || !w->page_next) goto done;
        }
        w->max_block = 100000 * level;
        uint32_t combined = 0;
        for (;;) {                                      /* one block */
            uint64_t magic = (uint64_t)take(&b, 24) << 24;
            magic |= take(&b, 24);
            uint32_t stored = take(&b, 32);
            if (magic == 0x177245385090ull) {
                if (stored != combined) goto done;
                break;
            }
            if (magic != 0x314159265359ull || take(&b, 1)) goto done;   /* randomised: left to libbz2 */
            uint32_t counts[256];
            int32_t orig_ptr, n = read_symbols(&b, w, &orig_ptr, counts);
            if (n <= 0 || !inverse_bwt(w, n, orig_ptr, counts)) goto done;
            Py_ssize_t made = undo_runs(w->block, n, out + o, size - o);
            if (made < 0 || ~crc_update(0xFFFFFFFFu, out + o, (size_t)made) != stored) goto done;
            o += made;
            combined = ((combined << 1) | (combined >> 31)) ^ stored;
        }
        if (overrun(&b)) goto done;
        Py_ssize_t next = b.pos + b.past - b.count / 8;         /* the byte after this stream */
        if (next >= len) break;
        if (len - next < 4 || memcmp(data + next, "BZh", 3)) goto done;
    }
    ok = (o == size);
done:
    free_work(w);
    return ok;
}

static PyObject *decompress(PyObject *self, PyObject *args) {
    Py_buffer in;
    Py_ssize_t size;
    if (!PyArg_ParseTuple(args, "y*n", &in, &size)) return NULL;
    if (size < 0 || size > 256 * in.len + (1 << 20)) {     /* no allocation a damaged header asks for */
        PyBuffer_Release(&in);
        Py_RETURN_NONE;
    }
    PyObject *result = PyBytes_FromStringAndSize(NULL, size);
    if (!result) { PyBuffer_Release(&in); return NULL; }
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = decode_all(in.buf, in.len, (uint8_t *)PyBytes_AS_STRING(result), size);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&in);
    if (!ok) { Py_DECREF(result); Py_RETURN_NONE; }
    return result;
}

static PyMethodDef methods[] = {
    {"decompress", decompress, METH_VARARGS,
     "decompress(data, size) -> bytes | None: bzip2 stream(s) of size bytes, or None (ask the bz2 module)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_bunzip", NULL, -1, methods};

PyMODINIT_FUNC PyInit__bunzip(void) {
    make_crc_tables();
    return PyModule_Create(&module);
}
