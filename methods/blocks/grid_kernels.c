/* Row-sparse training kernels for dense feature grids (methods/blocks/native.py loads this file).
 *
 * A grid's backward touches ~90k of its ~1M rows per DF batch, each many times (the coarse levels are
 * shared by every record). In PyTorch the sparse gradient takes a mark, a nonzero, a slot gather and a
 * scatter-add over every corner (~11 ms per table on a 2-core CPU); here it is one pass over the corners
 * into a dense scratch table and one scan of the touched marks, for all tables that share a lookup.
 * The Adam step over the touched rows is one pass too, instead of gathers and scatters per moment.
 *
 * Plain C, no PyTorch headers: compiled in a second by the system C compiler and called through
 * ctypes with raw pointers to contiguous float32 / int32 / int64 buffers. Summation order equals
 * the PyTorch path's (corners in order), so results agree to float32 rounding. */
#include <stdint.h>
#include <string.h>
#include <math.h>

/* For corner k (row index[k], weight weight[k], query row k / corners): scratch[row] += weight * grad[k /
 * corners] (cols floats per row), mark[row] = 1. Then, in ascending row order, each marked row is
 * written to rows_out / values_out, its scratch row and mark cleared (both are left all zero, ready for
 * the next call). Returns the number of touched rows, or -1 - k if corner k names a row outside the
 * table (nothing is then written to the outputs; the caller clears the scratch). */
int64_t grid_row_gradients(const int32_t *index, const float *weight, int64_t n_corners, int64_t corners,
                           const float *grad, int64_t cols, float *scratch, uint8_t *mark, int64_t n_rows,
                           int64_t *rows_out, float *values_out)
{
    for (int64_t k = 0; k < n_corners; ++k) {
        const int64_t r = index[k];
        if (r < 0 || r >= n_rows)
            return -1 - k;
        const float w = weight[k];
        const float *g = grad + (k / corners) * cols;
        float *acc = scratch + r * cols;
        mark[r] = 1;
        for (int64_t c = 0; c < cols; ++c)
            acc[c] += w * g[c];
    }
    int64_t n = 0;
    for (int64_t r = 0; r < n_rows; ++r) {
        if (!mark[r])
            continue;
        mark[r] = 0;
        rows_out[n] = r;
        memcpy(values_out + n * cols, scratch + r * cols, (size_t)cols * sizeof(float));
        memset(scratch + r * cols, 0, (size_t)cols * sizeof(float));
        ++n;
    }
    return n;
}

/* Adam with per-row step counters on the given rows of one table (cols floats per row), tiny-cuda-nn's
 * form: t = ++steps[row]; m += (1 - b1)(g - m); v = b2 v + (1 - b2) g^2;
 * p -= lr_table[t] m / (sqrt(v) + eps), with lr_table[t] = lr sqrt(1 - b2^t) / (1 - b1^t). grad holds
 * the rows' gradients in the order of rows (l2 times the row's value is added to each). Returns 0, or
 * -1 - i (before changing anything) if rows[i] is outside the table or its step would pass the lr table. */
int64_t adam_rows(float *param, float *exp_avg, float *exp_avg_sq, int32_t *steps, int64_t n_rows,
                  const int64_t *rows, const float *grad, int64_t n, int64_t cols, const float *lr_table,
                  int64_t n_lr, float b1, float b2, float eps, float l2)
{
    const float one_m_b1 = 1.0f - b1, one_m_b2 = 1.0f - b2;
    for (int64_t i = 0; i < n; ++i)
        if (rows[i] < 0 || rows[i] >= n_rows || (int64_t)steps[rows[i]] + 1 >= n_lr)
            return -1 - i;
    for (int64_t i = 0; i < n; ++i) {
        const int64_t r = rows[i];
        const int32_t t = ++steps[r];
        const float lr_t = lr_table[t];
        float *p = param + r * cols, *m = exp_avg + r * cols, *v = exp_avg_sq + r * cols;
        const float *g = grad + i * cols;
        for (int64_t c = 0; c < cols; ++c) {
            const float gc = l2 != 0.0f ? g[c] + l2 * p[c] : g[c];
            m[c] = m[c] + one_m_b1 * (gc - m[c]);
            v[c] = v[c] * b2 + one_m_b2 * (gc * gc);
            p[c] = p[c] - (m[c] * lr_t) / (sqrtf(v[c]) + eps);
        }
    }
    return 0;
}

/* out[i] = table[index[i]] for rows of `width` floats, i in [0, n): the plain random-row gather that
 * the roofline (harness/bench/roofline.py) takes as this machine's gather reference, no checks (the caller
 * draws the indices inside the table). */
void gather_rows(const float *table, const int64_t *index, int64_t n, int64_t width, float *out)
{
    for (int64_t i = 0; i < n; ++i)
        memcpy(out + i * width, table + index[i] * width, (size_t) width * sizeof(float));
}
