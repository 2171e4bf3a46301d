/* Stage 6, stair dimensions (stairs.estimate_stairs), in one compiled call (issue 13: stairs
<= 0.1 ms; the numpy form took ~0.45 ms per stair frame in ~150 small calls).

The same algorithm as the numpy form, frozen in efrs_service/benchmarks/reference_stairs.py as
the tests' oracle, statement for statement. Everything that decides (the grid's rows and columns,
the point selections of each band, tread, face and ray fan) is computed in the points' own
precision exactly as numpy computes it: a float32 row against Python floats in float32, the rest
in double. So the bands, the lines and every yes / no are the numpy form's to the bit. The plane
fits' sums run in another order than numpy's pairwise sums and BLAS's dot products: slope, width
and height agree to ~1e-12, not to the bit.

The grid is one bit per cell, a row of 64-bit words per z row: a band's occupied columns are
the popcount of the OR of its rows, built by doubling as the numpy form ORs its byte rows.

estimate(x, z, d, min_line_points, max_lines, min_riser_m, min_tread_m, edge_margin_m, column_m,
         max_points, camera_at_origin, min_cut_tread_m)
    -> None or (width_m or None, height_m, low, high)
tread_lines(x, z, d, count, column_m, rows_per_band) -> [line, ...]
a line: (z_median, x_max, inliers, x_min, columns). x, z: 1-D float32 or float64 buffers of one
dtype, any stride; every point (after thinning) finite.
*/
#include "_profile.h"
#include <stdint.h>

#define ESTIMATE_ROWS_PER_BAND 8
#define MOST_LINES 64
#define MOST_ROWS ((Py_ssize_t)1 << 16)
#define MOST_COLUMNS 4096 /* 64 words a row: the column sets below live on the stack */
/* riser_face_top's and ray_planes' and tread_slope's fixed arguments, as the numpy form calls them */
#define FACE_MAX_RISER_M 0.25
#define FACE_MARGIN_M 0.03
#define FACE_MIN_POINTS 10
#define MIN_CELLS 3
#define MAX_SLOPE 0.14
#define TRIM_M 0.03
#define MIN_DEPTH_M 0.1
#define ITERATIONS 2
#define MAX_POINTS_PER_TREAD 1000
#define SLOPE_COLUMN_M 0.01

/* Working memory, one buffer per purpose, kept between calls and grown when a call needs more: a
   window's arrays run to a few hundred kB, which malloc would map and the kernel fault in afresh
   on every frame. Safe because the functions hold the GIL throughout and never call back into
   Python while a buffer is in use; no two uses of one buffer overlap. */
enum { POINT_BUFFER, GRID_BUFFER, RUN_BUFFER, SCORE_BUFFER, MEMBER_BUFFER, COLUMN_BUFFER, HISTOGRAM_BUFFER, FACE_BUFFER,
       RAY_BUFFER, SLOPE_BUFFER, N_BUFFERS };
static struct {
    void *data;
    size_t size;
} buffers[N_BUFFERS];

static void *scratch(int which, size_t bytes, int zeroed) {
    if (bytes == 0) bytes = 1;
    if (buffers[which].size < bytes) {
        void *data = PyMem_Realloc(buffers[which].data, bytes);
        if (!data) {
            PyErr_NoMemory();
            return NULL;
        }
        buffers[which].data = data, buffers[which].size = bytes;
    }
    if (zeroed) memset(buffers[which].data, 0, bytes);
    return buffers[which].data;
}

static void free_buffers(void *module) {
    (void)module;
    for (int i = 0; i < N_BUFFERS; i++) PyMem_Free(buffers[i].data), buffers[i].data = NULL, buffers[i].size = 0;
}

typedef struct {
    double z_median, x_max, x_min;
    Py_ssize_t inliers, columns;
} Line;

typedef struct {
    Row xs, zs;
    Py_ssize_t n, step; /* points after thinning, and the stride over the rows */
    int f32;
    double *x, *z; /* the thinned points, contiguous (exact: float32 values fit a double) */
} Points;

static inline double X(const Points *p, Py_ssize_t i) { return p->x[i]; }
static inline double Z(const Points *p, Py_ssize_t i) { return p->z[i]; }

/* numpy's arithmetic of a row value v with Python floats: in float32 on a float32 row (NEP 50). */
static inline double sub_div(int f32, double v, double a, double b) {
    return f32 ? (double)(((float)v - (float)a) / (float)b) : (v - a) / b;
}
static inline double sub_mul(int f32, double v, double a, double b) {
    return f32 ? (double)(((float)v - (float)a) * (float)b) : (v - a) * b;
}
static inline int within(int f32, double v, double centre, double d) { /* |v - centre| <= d */
    return f32 ? fabsf((float)v - (float)centre) <= (float)d : fabs(v - centre) <= d;
}
static inline int less_eq(int f32, double v, double a) { return f32 ? (float)v <= (float)a : v <= a; }
static inline int greater(int f32, double v, double a) { return f32 ? (float)v > (float)a : v > a; }
static inline double quotient(int f32, double a, double b) { return f32 ? (double)((float)a / (float)b) : a / b; }

typedef struct {
    const Points *p;
    double d, step, column_m, z0, x0;
    int rows_per_band;
    Py_ssize_t n_rows, n_cols, words;
    int *row, *col; /* each point's cell */
    uint64_t *bits; /* n_rows x words */
} Grid;

/* math.floor((v - origin) / size) as an index, clipped to [-1, limit + 1] before the cast. */
static Py_ssize_t floor_index(double v, double origin, double size, Py_ssize_t limit) {
    double index = floor((v - origin) / size);
    if (!(index >= -1.0)) return -1;
    if (index > (double)limit + 1.0) return limit + 1;
    return (Py_ssize_t)index;
}
static Py_ssize_t row_of(const Grid *g, double z) { return floor_index(z, g->z0, g->step, g->n_rows); }
static Py_ssize_t col_of(const Grid *g, double x) { return floor_index(x, g->x0, g->column_m, g->n_cols); }
static Py_ssize_t clip(Py_ssize_t v, Py_ssize_t hi) { return v < 0 ? 0 : v > hi ? hi : v; }

/* The cells [first, last] that may hold a value in [low, high] as numpy's float32 arithmetic
   places it: two cells of margin either side, far more than its rounding. Every exact selection
   below first skips the points outside them on the int rows and columns alone. */
typedef struct {
    int first, last;
} Cells;
static Cells cells_between(double low, double high, double origin, double size) {
    double first = floor((low - origin) / size) - 2.0, last = floor((high - origin) / size) + 2.0;
    return (Cells){first < -1.0 ? -1 : first > (double)INT_MAX - 4 ? INT_MAX - 4 : (int)first,
                   last < -1.0 ? -1 : last > (double)INT_MAX - 4 ? INT_MAX - 4 : (int)last};
}
static inline int in_cells(int cell, Cells c) { return cell >= c.first && cell <= c.last; }

/* Set bits of a word, inline on every target (the builtin is a library call without POPCNT). */
static inline int ones(uint64_t v) {
    v -= (v >> 1) & 0x5555555555555555u;
    v = (v & 0x3333333333333333u) + ((v >> 2) & 0x3333333333333333u);
    return (int)((((v + (v >> 4)) & 0x0f0f0f0f0f0f0f0fu) * 0x0101010101010101u) >> 56);
}

/* The grid's rows [first, last) of _rows(low_z, high_z); a NaN bound means open. */
static void rows_between(const Grid *g, double low_z, double high_z, Py_ssize_t *first, Py_ssize_t *last) {
    *first = isnan(low_z) ? 0 : clip(row_of(g, low_z), g->n_rows);
    *last = isnan(high_z) ? g->n_rows : clip(row_of(g, high_z) + 1, g->n_rows);
}

static uint64_t column_mask(Py_ssize_t word, Py_ssize_t first, Py_ssize_t last) {
    Py_ssize_t lo = word * 64, hi = lo + 64;
    if (last <= lo || first >= hi) return 0;
    uint64_t mask = ~(uint64_t)0;
    if (first > lo) mask &= ~(uint64_t)0 << (first - lo);
    if (last < hi) mask &= ~(uint64_t)0 >> (hi - last);
    return mask;
}

/* Occupied cells in rows [r0, r1) x columns [c0, c1). */
static Py_ssize_t count_cells(const Grid *g, Py_ssize_t r0, Py_ssize_t r1, Py_ssize_t c0, Py_ssize_t c1) {
    Py_ssize_t count = 0;
    for (Py_ssize_t w = 0; w < g->words; w++) {
        uint64_t mask = column_mask(w, c0, c1);
        if (!mask) continue;
        for (Py_ssize_t r = r0; r < r1; r++) count += ones(g->bits[r * g->words + w] & mask);
    }
    return count;
}

/* The columns in [c0, c1) occupied anywhere in rows [r0, r1), as words (OR of the rows). */
static void any_rows(const Grid *g, Py_ssize_t r0, Py_ssize_t r1, Py_ssize_t c0, Py_ssize_t c1, uint64_t *out) {
    for (Py_ssize_t w = 0; w < g->words; w++) {
        uint64_t acc = 0;
        for (Py_ssize_t r = r0; r < r1; r++) acc |= g->bits[r * g->words + w];
        out[w] = acc & column_mask(w, c0, c1);
    }
}

static Py_ssize_t popcount_words(const uint64_t *w, Py_ssize_t n) {
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < n; i++) count += ones(w[i]);
    return count;
}

/* _Grid: rows of 2d / rows_per_band, columns of column_m, from the points' minima. Returns -1
   with an error set. */
/* The thinned points into p->x, p->z and their minima; 0 if one is not finite. Split by dtype so
   that each loop is a plain strided load. */
#define GATHER(type)                                                                                                \
    for (Py_ssize_t i = 0; i < p->n; i++) {                                                                         \
        type x = *(const type *)(xb + i * xs), z = *(const type *)(zb + i * zs);                                    \
        p->x[i] = x, p->z[i] = z;                                                                                   \
        finite &= isfinite(x) && isfinite(z);                                                                       \
        x0 = x < x0 ? x : x0, z0 = z < z0 ? z : z0;                                                                 \
    }
static int gather(Points *p, double *x_min, double *z_min) {
    const char *xb = p->xs.data, *zb = p->zs.data;
    Py_ssize_t xs = p->xs.stride * p->step, zs = p->zs.stride * p->step;
    int finite = 1;
    if (p->f32) {
        float x0 = INFINITY, z0 = INFINITY;
        GATHER(float)
        *x_min = x0, *z_min = z0;
    } else {
        double x0 = INFINITY, z0 = INFINITY;
        GATHER(double)
        *x_min = x0, *z_min = z0;
    }
    return finite;
}

/* _Grid: rows of 2d / rows_per_band, columns of column_m, from the points' minima. Returns -1
   with an error set. */
static int build_grid(Grid *g, Points *p, double d, double column_m, int rows_per_band) {
    g->p = p, g->d = d, g->column_m = column_m, g->rows_per_band = rows_per_band;
    g->step = 2.0 * d / rows_per_band;
    g->row = scratch(POINT_BUFFER, (sizeof(int) * 2 + sizeof(double) * 2) * (size_t)p->n, 0);
    if (!g->row) return -1;
    g->col = g->row + p->n;
    p->x = (double *)(g->col + p->n), p->z = p->x + p->n; /* 8 n bytes in: aligned */
    if (!gather(p, &g->x0, &g->z0)) {
        Py_ssize_t i = 0;
        while (isfinite(p->x[i]) && isfinite(p->z[i])) i++;
        PyErr_Format(PyExc_ValueError, "estimate_stairs: point %zd is not finite (x %s, z %s)", i * p->step,
                     isfinite(p->x[i]) ? "finite" : "NaN or infinite", isfinite(p->z[i]) ? "finite" : "NaN or infinite");
        return -1;
    }
    double max_row = 0.0, max_col = 0.0;
    if (p->f32) {
        float z0 = (float)g->z0, x0 = (float)g->x0, step = (float)g->step, width = (float)column_m;
        for (Py_ssize_t i = 0; i < p->n; i++) {
            float r = ((float)p->z[i] - z0) / step, c = ((float)p->x[i] - x0) / width;
            max_row = r > max_row ? r : max_row, max_col = c > max_col ? c : max_col;
            g->row[i] = r < (float)MOST_ROWS ? (int)r : 0, g->col[i] = c < (float)MOST_COLUMNS ? (int)c : 0;
        }
    } else {
        for (Py_ssize_t i = 0; i < p->n; i++) {
            double r = (p->z[i] - g->z0) / g->step, c = (p->x[i] - g->x0) / column_m;
            max_row = r > max_row ? r : max_row, max_col = c > max_col ? c : max_col;
            g->row[i] = r < (double)MOST_ROWS ? (int)r : 0, g->col[i] = c < (double)MOST_COLUMNS ? (int)c : 0;
        }
    }
    if (!(max_row < (double)MOST_ROWS && max_col < (double)MOST_COLUMNS)) {
        PyErr_Format(PyExc_ValueError, "estimate_stairs: the points span more than %zd rows of 2d / %d or %d columns "
                     "of column_m: no stair window does", MOST_ROWS, rows_per_band, MOST_COLUMNS);
        return -1;
    }
    g->n_rows = (Py_ssize_t)max_row + rows_per_band + 1, g->n_cols = (Py_ssize_t)max_col + 1;
    g->words = (g->n_cols + 63) / 64;
    g->bits = scratch(GRID_BUFFER, sizeof(uint64_t) * (size_t)(g->n_rows * g->words), 1);
    if (!g->bits) return -1;
    for (Py_ssize_t i = 0; i < p->n; i++) g->bits[g->row[i] * g->words + g->col[i] / 64] |= (uint64_t)1 << (g->col[i] % 64);
    return 0;
}

/* _occupied_in_runs for one height: the occupied columns of every run of `height` rows, by its
   first row (n_rows - height + 1 of them). `scratch` holds 2 x n_rows x words. */
static void run_counts(const Grid *g, int height, int *out, uint64_t *scratch) {
    Py_ssize_t words = g->words, n = g->n_rows;
    uint64_t *run = scratch, *next = scratch + n * words;
    memcpy(run, g->bits, sizeof(uint64_t) * (size_t)(n * words));
    Py_ssize_t span = 1, rows = n; /* run[r]: OR of rows r .. r + span - 1, for r < rows */
    while (2 * span <= height) {
        for (Py_ssize_t r = 0; r + span < rows; r++)
            for (Py_ssize_t w = 0; w < words; w++) next[r * words + w] = run[r * words + w] | run[(r + span) * words + w];
        rows -= span, span *= 2;
        uint64_t *t = run;
        run = next, next = t;
    }
    Py_ssize_t extra = height - span; /* a height between two powers: two overlapping runs */
    for (Py_ssize_t r = 0; r + extra < rows; r++) {
        Py_ssize_t count = 0;
        for (Py_ssize_t w = 0; w < words; w++)
            count += ones(run[r * words + w] | run[(r + extra) * words + w]);
        out[r] = (int)count;
    }
}

/* _bands: centre height and occupied columns of up to `count` bands, greedily from the strongest.
   Returns how many, or -1 with an error set. */
static int bands(const Grid *g, int count, double *centres, Py_ssize_t *columns) {
    int k = g->rows_per_band, half = k / 2;
    Py_ssize_t n = g->n_rows, n_scores = n - k + 1;
    int *scores = scratch(SCORE_BUFFER, sizeof(int) * (size_t)(2 * n), 0);
    uint64_t *runs = scratch(RUN_BUFFER, sizeof(uint64_t) * (size_t)(2 * n * g->words), 0);
    if (!scores || !runs) return -1;
    int *half_scores = scores + n;
    run_counts(g, k, scores, runs);
    run_counts(g, half, half_scores, runs);
    int found = 0;
    for (; found < count; found++) {
        Py_ssize_t start = 0;
        for (Py_ssize_t s = 1; s < n_scores; s++)
            if (scores[s] > scores[start]) start = s;
        int best = scores[start];
        if (best <= 0) break;
        Py_ssize_t core = start;
        for (Py_ssize_t s = start + 1; s < start + k - half + 1; s++)
            if (half_scores[s] > half_scores[core]) core = s;
        centres[found] = g->z0 + ((double)core + 0.5 * half) * g->step;
        columns[found] = best;
        Py_ssize_t centred = core + half / 2 - k / 2;
        Py_ssize_t lo = centred - 3 * k / 2 + 1, hi = centred + 3 * k / 2;
        lo = lo < 0 ? 0 : lo, hi = hi < 0 ? 0 : hi > n_scores ? n_scores : hi;
        for (Py_ssize_t s = lo; s < hi; s++) scores[s] = -1;
    }
    return found;
}

/* _line_statistics for one band: its points within +-d of the centre, their x extent, and the
   median of their z with each x column weighted once on a d / 40 histogram. -1 with an error. */
static int line_statistics(const Grid *g, double centre, Py_ssize_t n_columns, Line *line) {
    const Points *p = g->p;
    double d = g->d, resolution = d / 40.0, low = centre - d;
    Py_ssize_t *members = scratch(MEMBER_BUFFER, sizeof(Py_ssize_t) * (size_t)(2 * p->n), 0);
    int *per_column = scratch(COLUMN_BUFFER, sizeof(int) * (size_t)g->n_cols, 1);
    if (!members || !per_column) return -1;
    Py_ssize_t *bins = members + p->n, n = 0, max_bin = 0;
    double x_max = -INFINITY, x_min = INFINITY;
    Cells band = cells_between(centre - d, centre + d, g->z0, g->step);
    for (Py_ssize_t i = 0; i < p->n; i++) {
        if (!in_cells(g->row[i], band)) continue;
        double z = Z(p, i);
        if (!within(p->f32, z, centre, d)) continue;
        double x = X(p, i);
        x_max = x > x_max ? x : x_max, x_min = x < x_min ? x : x_min;
        per_column[g->col[i]]++;
        Py_ssize_t bin = (Py_ssize_t)sub_div(p->f32, z, low, resolution);
        bins[n] = bin, members[n++] = i;
        if (bin > max_bin) max_bin = bin;
    }
    double *histogram = scratch(HISTOGRAM_BUFFER, sizeof(double) * ((size_t)max_bin + 1), 1);
    if (!histogram) return -1;
    for (Py_ssize_t j = 0; j < n; j++) histogram[bins[j]] += 1.0 / (double)per_column[g->col[members[j]]];
    for (Py_ssize_t b = 1; b <= max_bin; b++) histogram[b] += histogram[b - 1];
    double target = 0.5 * histogram[max_bin];
    Py_ssize_t median_bin = 0;
    while (median_bin < max_bin && histogram[median_bin] < target) median_bin++;
    if (histogram[median_bin] < target) median_bin++; /* searchsorted past the end */
    *line = (Line){low + ((double)median_bin + 0.5) * resolution, x_max, x_min, n, n_columns};
    return 0;
}

static int is_cut_tread(const Line *line, const Grid *g) { return row_of(g, line->z_median - 2.0 * g->d) < 0; }

static int is_face_slice(const Line *line, const Grid *g) {
    double d = g->d;
    Py_ssize_t first = clip(col_of(g, line->x_min), g->n_cols), last = clip(col_of(g, line->x_max) + 1, g->n_cols);
    uint64_t band[g->words], beneath[g->words];
    Py_ssize_t r0, r1;
    rows_between(g, line->z_median - d, line->z_median + d, &r0, &r1);
    any_rows(g, r0, r1, first, last, band);
    rows_between(g, line->z_median - 3.0 * d, line->z_median - 2.0 * d, &r0, &r1);
    any_rows(g, r0, r1, first, last, beneath);
    Py_ssize_t columns = popcount_words(band, g->words), both = 0;
    for (Py_ssize_t w = 0; w < g->words; w++) both += ones(band[w] & beneath[w]);
    return columns > 0 && (double)both >= 0.5 * (double)columns;
}

static int tread_end_in_view(const Line *line, const Grid *g, double margin_m) {
    double d = g->d;
    Py_ssize_t r0, r1, end = clip(col_of(g, line->x_max - margin_m), g->n_cols);
    rows_between(g, line->z_median + 2.0 * d, NAN, &r0, &r1);
    if (count_cells(g, r0, r1, end, g->n_cols) >= MIN_CELLS) return 1; /* a riser going up */
    Py_ssize_t beyond = clip(col_of(g, line->x_max) + 1, g->n_cols);
    rows_between(g, NAN, line->z_median - 2.0 * d, &r0, &r1);
    return count_cells(g, r0, r1, beyond, g->n_cols) >= MIN_CELLS;
}

/* The k-th smallest of values[0 .. n) (numpy's partition), reordering them. */
static double kth_smallest(double *values, Py_ssize_t n, Py_ssize_t k) {
    Py_ssize_t lo = 0, hi = n - 1;
    while (lo < hi) {
        double pivot = values[lo + (hi - lo) / 2];
        Py_ssize_t i = lo, j = hi;
        while (i <= j) {
            while (values[i] < pivot) i++;
            while (values[j] > pivot) j--;
            if (i <= j) {
                double t = values[i];
                values[i++] = values[j], values[j--] = t;
            }
        }
        if (k <= j) hi = j;
        else if (k >= i) lo = i;
        else break;
    }
    return values[k];
}

/* riser_face_top: the nosing's height above the line's end from the riser face rising there; 0
   with *found = 0 unless the face visibly ends in a nosing. -1 with an error. */
static int riser_face_top(const Line *line, const Grid *g, double *top, int *found) {
    const Points *p = g->p;
    double d = g->d, above = line->z_median + 2.0 * d, ceiling = line->z_median + FACE_MAX_RISER_M + d;
    *found = 0;
    double *face = scratch(FACE_BUFFER, sizeof(double) * (size_t)p->n + (size_t)g->n_rows, 1);
    if (!face) return -1;
    unsigned char *rows = (unsigned char *)(face + p->n);
    Py_ssize_t n = 0;
    Cells face_rows = cells_between(above, ceiling, g->z0, g->step),
          face_cols = cells_between(line->x_max - FACE_MARGIN_M, line->x_max + FACE_MARGIN_M, g->x0, g->column_m);
    for (Py_ssize_t i = 0; i < p->n; i++) {
        if (!in_cells(g->row[i], face_rows) || !in_cells(g->col[i], face_cols)) continue;
        double z = Z(p, i);
        if (!within(p->f32, X(p, i), line->x_max, FACE_MARGIN_M) || !greater(p->f32, z, above) ||
            !less_eq(p->f32, z, ceiling))
            continue;
        face[n++] = z;
        rows[g->row[i]] = 1;
    }
    if (n >= FACE_MIN_POINTS) {
        /* The face must rise from the tread without a gap bigger than a band. */
        Py_ssize_t first = 0, gap = 0, last = -1;
        while (!rows[first]) first++;
        for (Py_ssize_t r = first; r < g->n_rows; r++) {
            if (!rows[r]) continue;
            if (last >= 0 && r - last > g->rows_per_band) gap = 1;
            last = r;
        }
        if (first <= row_of(g, line->z_median + 3.0 * d) && !gap) {
            double value = kth_smallest(face, n, n - 1 - n / 100);
            Py_ssize_t r0, r1, from = clip(col_of(g, line->x_max + FACE_MARGIN_M) + 1, g->n_cols);
            rows_between(g, value - d, value + 2.0 * d, &r0, &r1);
            if (count_cells(g, r0, r1, from, g->n_cols) >= MIN_CELLS) *top = value, *found = 1;
        }
    }
    return 0;
}

/* ray_planes: the shared slope and per-tread offsets of the planes z = a_k + s x, fitted to the
   range along each point's ray. 1 with them, 0 where the treads do not allow it, -1 with an error. */
static int ray_planes(const Grid *g, const Line *lines, int count, double *slope_out, double *offsets) {
    const Points *p = g->p;
    double d = g->d;
    double *ray = scratch(RAY_BUFFER, sizeof(double) * 6 * (size_t)(count * MAX_POINTS_PER_TREAD), 0);
    if (!ray) return -1;
    Py_ssize_t capacity = count * MAX_POINTS_PER_TREAD, n = 0;
    double *rho = ray, *cos_ = ray + capacity, *sin_ = ray + 2 * capacity, *group = ray + 3 * capacity,
           *relative = ray + 4 * capacity, *selection = ray + 5 * capacity;
    int status = 0;
    for (int k = 0; k < count; k++) {
        const Line *line = &lines[k];
        double lo = line->x_min + TRIM_M, hi = line->x_max - TRIM_M;
        if (hi - lo < 0.05 || line->z_median > -MIN_DEPTH_M) goto done;
        double lo_ratio = lo / line->z_median, hi_ratio = hi / line->z_median;
        Py_ssize_t inside = 0;
        Cells rows = cells_between(line->z_median - 2.0 * d, line->z_median + 2.0 * d, g->z0, g->step);
        for (int pass = 0; pass < 2; pass++) {
            Py_ssize_t stride = pass ? (inside + MAX_POINTS_PER_TREAD - 1) / MAX_POINTS_PER_TREAD : 1, seen = 0;
            for (Py_ssize_t i = 0; i < p->n; i++) {
                if (!in_cells(g->row[i], rows)) continue;
                double x = X(p, i), z = Z(p, i), ratio = quotient(p->f32, x, z);
                if (!within(p->f32, z, line->z_median, 2.0 * d) || !less_eq(p->f32, ratio, lo_ratio) ||
                    !less_eq(p->f32, hi_ratio, ratio))
                    continue;
                if (pass && seen++ % stride == 0) {
                    rho[n] = sqrt(x * x + z * z), cos_[n] = x / rho[n], sin_[n] = z / rho[n], group[n] = k;
                    n++;
                } else if (!pass) {
                    inside++;
                }
            }
            if (!pass && inside < 5) goto done;
        }
    }
    double slope = 0.0;
    for (int k = 0; k < count; k++) offsets[k] = lines[k].z_median;
    for (int iteration = 0; iteration < ITERATIONS; iteration++) {
        for (Py_ssize_t i = 0; i < n; i++) {
            double d_offset = 1.0 / (sin_[i] - slope * cos_[i]);
            relative[i] = fabs(rho[i] - offsets[(int)group[i]] * d_offset) / rho[i];
        }
        memcpy(selection, relative, sizeof(double) * (size_t)n);
        double sigma = 1.4826 * kth_smallest(selection, n, n / 2) + 1e-4;
        double slope_slope = 0.0, slope_rhs = 0.0, cross[MOST_LINES] = {0}, diagonal[MOST_LINES] = {0},
               offset_rhs[MOST_LINES] = {0};
        for (Py_ssize_t i = 0; i < n; i++) {
            int k = (int)group[i];
            double d_offset = 1.0 / (sin_[i] - slope * cos_[i]);
            double residual = rho[i] - offsets[k] * d_offset;
            double weight = 1.0 / (rho[i] * rho[i]) * (relative[i] <= 3.0 * sigma ? 1.0 : 0.0);
            double d_slope = offsets[k] * cos_[i] * d_offset * d_offset;
            double w_slope = weight * d_slope, w_offset = weight * d_offset;
            slope_slope += w_slope * d_slope, slope_rhs += w_slope * residual;
            cross[k] += w_slope * d_offset, diagonal[k] += w_offset * d_offset, offset_rhs[k] += w_offset * residual;
        }
        double coupling = 0.0, coupled_rhs = 0.0;
        for (int k = 0; k < count; k++) {
            if (!(diagonal[k] > 0.0)) goto done;
            coupling += cross[k] * (cross[k] / diagonal[k]);
            coupled_rhs += cross[k] * (offset_rhs[k] / diagonal[k]);
        }
        double reduced = slope_slope - coupling;
        if (!(reduced > 0.0)) goto done;
        double step = (slope_rhs - coupled_rhs) / reduced;
        slope += step;
        for (int k = 0; k < count; k++) offsets[k] += (offset_rhs[k] - cross[k] * step) / diagonal[k];
        if (!isfinite(slope) || fabs(slope) > MAX_SLOPE) goto done;
    }
    *slope_out = slope;
    status = 1;
done:
    return status;
}

/* tread_slope: dz/dx shared by the treads, least squares over each tread's 1 cm columns (mean z
   of its inliers in each), the last TRIM_M at either end left out; 0 where too short to say,
   clipped to +-MAX_SLOPE. -1 with an error. */
static int tread_slope(const Grid *g, const Line *lines, int count, double *slope) {
    const Points *p = g->p;
    double d = g->d;
    double sxx = 0.0, sxz = 0.0, scale = 1.0 / SLOPE_COLUMN_M;
    for (int k = 0; k < count; k++) {
        const Line *line = &lines[k];
        double lo = line->x_min + TRIM_M, hi = line->x_max - TRIM_M;
        if (hi - lo < 0.05) continue;
        Py_ssize_t max_col = -1;
        Cells rows = cells_between(line->z_median - d, line->z_median + d, g->z0, g->step);
        for (Py_ssize_t i = 0; i < p->n; i++) {
            if (!in_cells(g->row[i], rows)) continue;
            double x = X(p, i);
            if (within(p->f32, Z(p, i), line->z_median, d) && less_eq(p->f32, lo, x) && less_eq(p->f32, x, hi)) {
                Py_ssize_t col = (Py_ssize_t)sub_mul(p->f32, x, lo, scale);
                if (col > max_col) max_col = col;
            }
        }
        if (max_col < 0) continue;
        double *sums = scratch(SLOPE_BUFFER, (sizeof(double) + sizeof(Py_ssize_t)) * ((size_t)max_col + 1), 1);
        if (!sums) return -1;
        Py_ssize_t *counts = (Py_ssize_t *)(sums + max_col + 1);
        for (Py_ssize_t i = 0; i < p->n; i++) {
            if (!in_cells(g->row[i], rows)) continue;
            double x = X(p, i), z = Z(p, i);
            if (within(p->f32, z, line->z_median, d) && less_eq(p->f32, lo, x) && less_eq(p->f32, x, hi)) {
                Py_ssize_t col = (Py_ssize_t)sub_mul(p->f32, x, lo, scale);
                sums[col] += z, counts[col]++;
            }
        }
        Py_ssize_t occupied = 0;
        double mean_x = 0.0, mean_z = 0.0;
        for (Py_ssize_t c = 0; c <= max_col; c++) {
            if (!counts[c]) continue;
            occupied++;
            mean_x += lo + ((double)c + 0.5) * SLOPE_COLUMN_M, mean_z += sums[c] / (double)counts[c];
        }
        if (occupied >= 3) {
            mean_x /= (double)occupied, mean_z /= (double)occupied;
            for (Py_ssize_t c = 0; c <= max_col; c++) {
                if (!counts[c]) continue;
                double dx = lo + ((double)c + 0.5) * SLOPE_COLUMN_M - mean_x;
                sxx += dx * dx, sxz += dx * (sums[c] / (double)counts[c] - mean_z);
            }
        }
    }
    double fitted = sxx <= 0.0 ? 0.0 : sxz / sxx;
    *slope = fitted > MAX_SLOPE ? MAX_SLOPE : fitted < -MAX_SLOPE ? -MAX_SLOPE : fitted;
    return 0;
}

static double mid_x(const Line *line) { return 0.5 * (line->x_min + line->x_max); }

static PyObject *line_tuple(const Line *line) {
    return Py_BuildValue("(ddndn)", line->z_median, line->x_max, line->inliers, line->x_min, line->columns);
}

static PyObject *result_tuple(double width, int has_width, double height, const Line *low, const Line *high) {
    PyObject *a = line_tuple(low), *b = a ? line_tuple(high) : NULL, *w = NULL, *result = NULL;
    if (b) w = has_width ? PyFloat_FromDouble(width) : Py_NewRef(Py_None);
    if (w) result = Py_BuildValue("(OdOO)", w, height, a, b);
    Py_XDECREF(a), Py_XDECREF(b), Py_XDECREF(w);
    return result;
}

/* face_estimate: a riser height from one tread and the riser face rising from its end. */
static PyObject *face_estimate(const Line *lines, int n_lines, const Grid *g, double min_riser_m,
                               double min_tread_m, int camera_at_origin) {
    int order[MOST_LINES];
    for (int i = 0; i < n_lines; i++) order[i] = i;
    for (int i = 1; i < n_lines; i++) /* stable, widest first */
        for (int j = i; j > 0 && lines[order[j]].columns > lines[order[j - 1]].columns; j--) {
            int t = order[j];
            order[j] = order[j - 1], order[j - 1] = t;
        }
    for (int i = 0; i < n_lines; i++) {
        const Line *line = &lines[order[i]];
        if ((double)line->columns * g->column_m < min_tread_m) continue;
        double top = 0.0, slope = 0.0, offset = line->z_median;
        int found;
        if (riser_face_top(line, g, &top, &found) < 0) return NULL;
        if (!found || top - line->z_median < min_riser_m) continue;
        if (camera_at_origin) {
            double plane_slope, plane_offset;
            int fitted = ray_planes(g, line, 1, &plane_slope, &plane_offset);
            if (fitted < 0) return NULL;
            if (fitted) slope = plane_slope, offset = plane_offset;
        }
        double height = (top - slope * line->x_max - offset) / sqrt(1.0 + slope * slope);
        Line nosing = {top, line->x_max, line->x_max, 0, 0};
        return result_tuple(0.0, 0, height, line, &nosing);
    }
    Py_RETURN_NONE;
}

static int read_points(PyObject *const *args, Py_buffer *views, Points *p, const char *function) {
    if (get_row(args[0], &views[0], &p->xs, function, "x") < 0) return -1;
    if (get_row(args[1], &views[1], &p->zs, function, "z") < 0) {
        PyBuffer_Release(&views[0]);
        return -1;
    }
    if (views[0].shape[0] != views[1].shape[0] || p->xs.is_float != p->zs.is_float) {
        PyErr_Format(PyExc_ValueError, "%s: x and z need the same number of values and one dtype, got %zd %s and %zd %s",
                     function, views[0].shape[0], p->xs.is_float ? "float32" : "float64", views[1].shape[0],
                     p->zs.is_float ? "float32" : "float64");
        PyBuffer_Release(&views[0]), PyBuffer_Release(&views[1]);
        return -1;
    }
    p->n = views[0].shape[0], p->step = 1, p->f32 = p->xs.is_float;
    return 0;
}

static int positive(double value, const char *function, const char *name) {
    if (value > 0.0 && isfinite(value)) return 0;
    char text[40];
    PyOS_snprintf(text, sizeof text, "%g", value);
    PyErr_Format(PyExc_ValueError, "%s: %s must be a positive finite number, got %s", function, name, text);
    return -1;
}

static PyObject *estimate_points(Points *p, double d, Py_ssize_t min_line_points, int max_lines,
                                 double min_riser_m, double min_tread_m, double edge_margin_m, double column_m,
                                 int camera_at_origin, double min_cut_tread_m) {
    Grid g;
    PyObject *result = NULL;
    if (build_grid(&g, p, d, column_m, ESTIMATE_ROWS_PER_BAND) < 0) goto done;
    double centres[MOST_LINES];
    Py_ssize_t columns[MOST_LINES];
    int n_bands = bands(&g, max_lines, centres, columns);
    if (n_bands < 0) goto done;
    /* A band's columns are known before its points are looked at: bands too short for a tread cost nothing more. */
    int kept[MOST_LINES + 1], n_kept = 0, lowest = -1, lowest_wide = 0;
    for (int i = 0; i < n_bands; i++) {
        if ((double)columns[i] * column_m >= min_tread_m) kept[n_kept++] = i;
        if (lowest < 0 || centres[i] < centres[lowest]) lowest = i;
    }
    if (n_kept == 0) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    for (int i = 0; i < n_kept; i++) lowest_wide |= kept[i] == lowest;
    if (!lowest_wide && (double)columns[lowest] * column_m >= min_cut_tread_m) kept[n_kept++] = lowest;
    Line lines[MOST_LINES + 1];
    int n_lines = 0;
    for (int i = 0; i < n_kept; i++) {
        Line line;
        if (line_statistics(&g, centres[kept[i]], columns[kept[i]], &line) < 0) goto done;
        if (line.inliers >= min_line_points &&
            ((double)line.columns * column_m >= min_tread_m || is_cut_tread(&line, &g)) && !is_face_slice(&line, &g))
            lines[n_lines++] = line;
    }
    for (int i = 1; i < n_lines; i++) /* stable, by height */
        for (int j = i; j > 0 && lines[j].z_median < lines[j - 1].z_median; j--) {
            Line t = lines[j];
            lines[j] = lines[j - 1], lines[j - 1] = t;
        }
    int strongest = -1, widest = -1;
    Py_ssize_t strongest_support = 0, widest_support = 0;
    for (int i = 0; i + 1 < n_lines; i++) {
        if (!(lines[i + 1].z_median - lines[i].z_median >= min_riser_m)) continue;
        Py_ssize_t support = lines[i].columns < lines[i + 1].columns ? lines[i].columns : lines[i + 1].columns;
        if (strongest < 0 || support > strongest_support) strongest = i, strongest_support = support;
        if (tread_end_in_view(&lines[i], &g, edge_margin_m) && tread_end_in_view(&lines[i + 1], &g, edge_margin_m) &&
            (widest < 0 || support > widest_support))
            widest = i, widest_support = support;
    }
    if (strongest < 0) {
        result = face_estimate(lines, n_lines, &g, min_riser_m, min_tread_m, camera_at_origin);
        goto done;
    }
    const Line *low = &lines[strongest], *high = &lines[strongest + 1];
    double slope = 0.0, offsets[2];
    int fitted = camera_at_origin ? ray_planes(&g, low, 2, &slope, offsets) : 0;
    if (fitted < 0) goto done;
    if (!fitted) {
        if (tread_slope(&g, low, 2, &slope) < 0) goto done;
        offsets[0] = low->z_median - slope * mid_x(low), offsets[1] = high->z_median - slope * mid_x(high);
    }
    double scale = 1.0 / sqrt(1.0 + slope * slope), height = (offsets[1] - offsets[0]) * scale, width = 0.0;
    int has_width = widest >= 0;
    if (has_width) {
        const Line *a = &lines[widest], *b = &lines[widest + 1];
        width = fabs((b->x_max + slope * b->z_median) - (a->x_max + slope * a->z_median)) * scale;
        /* no tread is that short: an end test was fooled, and a guess is worse than none */
        if (width < min_tread_m) has_width = 0;
    }
    result = result_tuple(width, has_width, height, low, high);
done:
    return result;
}

static PyObject *estimate(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 12) {
        PyErr_Format(PyExc_TypeError, "estimate takes 12 arguments (x, z, d, min_line_points, max_lines, min_riser_m, "
                     "min_tread_m, edge_margin_m, column_m, max_points, camera_at_origin, min_cut_tread_m), got %zd",
                     nargs);
        return NULL;
    }
    double d = PyFloat_AsDouble(args[2]), min_riser_m = PyFloat_AsDouble(args[5]), min_tread_m = PyFloat_AsDouble(args[6]),
           edge_margin_m = PyFloat_AsDouble(args[7]), column_m = PyFloat_AsDouble(args[8]),
           min_cut_tread_m = PyFloat_AsDouble(args[11]);
    Py_ssize_t min_line_points = PyLong_AsSsize_t(args[3]), max_lines = PyLong_AsSsize_t(args[4]),
               max_points = PyLong_AsSsize_t(args[9]);
    int camera_at_origin = PyObject_IsTrue(args[10]);
    if (PyErr_Occurred()) return NULL;
    if (positive(d, "estimate_stairs", "d") < 0 || positive(column_m, "estimate_stairs", "column_m") < 0) return NULL;
    if (max_lines < 0 || max_lines > MOST_LINES || max_points < 1) {
        PyErr_Format(PyExc_ValueError, "estimate_stairs: max_lines must lie in 0..%d and max_points be >= 1, got %zd "
                     "and %zd", MOST_LINES, max_lines, max_points);
        return NULL;
    }
    Py_buffer views[2];
    Points p;
    if (read_points(args, views, &p, "estimate_stairs") < 0) return NULL;
    PyObject *result;
    if (p.n == 0) {
        result = Py_NewRef(Py_None);
    } else {
        /* Near the camera a ToF slab holds far more points than centimetre lines need: an even
           stride over the raster order thins them uniformly. */
        if (p.n > max_points) p.step = (p.n + max_points - 1) / max_points, p.n = (p.n + p.step - 1) / p.step;
        result = estimate_points(&p, d, min_line_points, (int)max_lines, min_riser_m, min_tread_m, edge_margin_m,
                                 column_m, camera_at_origin, min_cut_tread_m);
    }
    PyBuffer_Release(&views[0]), PyBuffer_Release(&views[1]);
    return result;
}

static PyObject *tread_lines(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_Format(PyExc_TypeError, "tread_lines takes 6 arguments (x, z, d, count, column_m, rows_per_band), got %zd",
                     nargs);
        return NULL;
    }
    double d = PyFloat_AsDouble(args[2]), column_m = PyFloat_AsDouble(args[4]);
    Py_ssize_t count = PyLong_AsSsize_t(args[3]), rows_per_band = PyLong_AsSsize_t(args[5]);
    if (PyErr_Occurred()) return NULL;
    if (positive(d, "tread_lines", "d") < 0 || positive(column_m, "tread_lines", "column_m") < 0) return NULL;
    if (count < 0 || count > MOST_LINES || rows_per_band < 2 || rows_per_band > 64) {
        PyErr_Format(PyExc_ValueError, "tread_lines: count must lie in 0..%d and rows_per_band in 2..64, got %zd and %zd",
                     MOST_LINES, count, rows_per_band);
        return NULL;
    }
    Py_buffer views[2];
    Points p;
    if (read_points(args, views, &p, "tread_lines") < 0) return NULL;
    PyObject *result = PyList_New(0);
    Grid g = {0};
    if (!result || p.n == 0) goto done;
    double centres[MOST_LINES];
    Py_ssize_t columns[MOST_LINES];
    int n_bands = build_grid(&g, &p, d, column_m, (int)rows_per_band) < 0 ? -1 : bands(&g, (int)count, centres, columns);
    for (int i = 0; i < n_bands; i++) {
        Line line;
        PyObject *item = line_statistics(&g, centres[i], columns[i], &line) < 0 ? NULL : line_tuple(&line);
        if (!item || PyList_Append(result, item) < 0) {
            Py_XDECREF(item);
            n_bands = -1;
            break;
        }
        Py_DECREF(item);
    }
    if (n_bands < 0) Py_CLEAR(result);
done:
    PyBuffer_Release(&views[0]), PyBuffer_Release(&views[1]);
    return result;
}

static PyMethodDef methods[] = {
    {"estimate", (PyCFunction)(void (*)(void))estimate, METH_FASTCALL,
     "estimate(x, z, d, min_line_points, max_lines, min_riser_m, min_tread_m, edge_margin_m, column_m, max_points, "
     "camera_at_origin, min_cut_tread_m) -> None or (width_m or None, height_m, low, high)"},
    {"tread_lines", (PyCFunction)(void (*)(void))tread_lines, METH_FASTCALL,
     "tread_lines(x, z, d, count, column_m, rows_per_band) -> [(z_median, x_max, inliers, x_min, columns), ...]"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_stairs", "Stage 6, stair dimensions, compiled (see stairs.estimate_stairs).", -1, methods,
    NULL, NULL, NULL, free_buffers,
};

PyMODINIT_FUNC PyInit__stairs(void) { return PyModule_Create(&module_def); }
