/* CSV rows of numeric columns for rtdc_analysis.io.columns_csv (loaded with ctypes.PyDLL:
 * called with the GIL held, as Python's float formatting needs it).
 *
 * float64 fields are Python's repr (PyOS_double_to_string, format 'r'), NaN an empty
 * field; int64/uint64 in decimal; text columns come pre-formatted (blob + offsets).
 */
#include <stdint.h>
#include <string.h>

extern char *PyOS_double_to_string(double val, char format_code, int precision, int flags,
                                   int *type);
extern void PyMem_Free(void *p);
#define ADD_DOT_0 0x02

enum { K_F64 = 0, K_I64 = 1, K_U64 = 2, K_TEXT = 3 };

static int64_t put_u64(char *o, uint64_t v) {
    char tmp[24];
    int64_t n = 0;
    do {
        tmp[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    for (int64_t i = 0; i < n; i++) o[i] = tmp[n - 1 - i];
    return n;
}

/* Rows 0 .. nrows - 1; column c is data[c] (stride[c] elements apart) of kind kinds[c];
 * text columns use data[c] as the blob and aux[c] as its (nrows + 1) int64 offsets.
 * Returns the bytes written, -1 when cap is too small, -2 when formatting failed. */
int64_t rtdc_csv_rows(int64_t nrows, int64_t ncols, const int32_t *kinds, void *const *data,
                      const int64_t *stride, void *const *aux, char *out, int64_t cap) {
    int64_t pos = 0;
    for (int64_t r = 0; r < nrows; r++) {
        for (int64_t c = 0; c < ncols; c++) {
            if (cap - pos < 48) return -1;
            if (c) out[pos++] = ',';
            switch (kinds[c]) {
            case K_F64: {
                double v = ((const double *)data[c])[r * stride[c]];
                if (v != v) break;
                char *s = PyOS_double_to_string(v, 'r', 0, ADD_DOT_0, NULL);
                if (!s) return -2;
                size_t n = strlen(s);
                memcpy(out + pos, s, n);
                pos += (int64_t)n;
                PyMem_Free(s);
                break;
            }
            case K_I64: {
                int64_t v = ((const int64_t *)data[c])[r * stride[c]];
                if (v < 0) {
                    out[pos++] = '-';
                    pos += put_u64(out + pos, (uint64_t)0 - (uint64_t)v);
                } else {
                    pos += put_u64(out + pos, (uint64_t)v);
                }
                break;
            }
            case K_U64:
                pos += put_u64(out + pos, ((const uint64_t *)data[c])[r * stride[c]]);
                break;
            default: {
                const int64_t *offs = (const int64_t *)aux[c];
                int64_t n = offs[r + 1] - offs[r];
                if (cap - pos < n + 48) return -1;
                memcpy(out + pos, (const char *)data[c] + offs[r], (size_t)n);
                pos += n;
            }
            }
        }
        out[pos++] = '\n';
    }
    return pos;
}
