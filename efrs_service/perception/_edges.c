/* The edge search of change_point.py in one compiled pass (issue 14: <= 0.1 ms per frame).

The numpy form (efrs_service/benchmarks/reference_edges.py, the tests' oracle) spends ~0.3 ms
per frame, nearly all of it in the ~130 numpy calls it needs on ~100 columns, not in arithmetic.
This is the same algorithm, statement for statement and in the same floating-point order, so
that the two agree to the last bit on the same points: sums run in point order as np.bincount
and np.cumsum add them, medians are exact selections, and comparisons are made in the input's
own precision as numpy makes them against a Python float.

find_edges(x, z, x_from, x_to) -> None | (near_m, far_m, ((x_m, kind, before_deg, after_deg, rise_m), ...))
kind: 0 step up, 1 step down, 2 slope break. x and z: 1-D float32 or float64 buffers, any stride.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "_profile.h"

#define COLUMN_M 0.02
#define STEP_M 0.05             /* a height change this large between neighbouring columns is a step */
#define MIN_RUN_COLUMNS 3       /* a level is a surface only if several columns share it */
#define MIN_COLUMN_POINTS 3
#define MAX_POINTS 3000
#define MIN_BREAK_DEG 3.0       /* below the shallowest ramp (4 deg) */
#define MAX_SURFACE_SD_M 0.025  /* a column spread more than this in z holds a riser face */
#define MIN_SIDE_M 0.16         /* each side of a slope break must be seen this far */
#define MIN_NEAR_SIDE_M 0.25    /* the view's nearest strip can lean: a near side must be longer */
#define MAX_BREAK_GAP_M 0.03    /* the two lines of a break meet (a step would leave a gap) */
#define REFINE_NEAR_M 0.1       /* where a level's own density is measured, from its edge */
#define REFINE_FAR_M 0.2
#define RISER_SEARCH_M 0.15
#define MIN_FACE_POINTS 8
#define TOP_BAND_M 0.03         /* a tread's top surface: points this close below its median height */
#define BREAK_F 25.0            /* how much better two lines must fit than one */

enum { STEP_UP = 0, STEP_DOWN = 1, BREAK = 2 };

typedef struct {
    double x, before, after, rise;
    int kind;
} Edge;

typedef struct {
    Py_ssize_t n;           /* points kept */
    double *x, *z;          /* kept points */
    double *scratch;        /* n doubles, for medians */
    Py_ssize_t n_filled;    /* columns with >= MIN_COLUMN_POINTS points */
    double *lowest;         /* running median of the filled columns' lowest points */
    double (*moments)[6];   /* n, sx, sz, sxx, sxz, szz per filled column (zero for a face's column) */
    double (*cum)[6];       /* cumulative moments, for the break search */
    double *col_x;          /* filled columns' centres */
} Profile;

static int compare_doubles(const void *a, const void *b) {
    double u = *(const double *)a, v = *(const double *)b;
    return (u > v) - (u < v);
}

/* statistics.median / np.median: the middle value, or the mean of the middle two. Sorts `v`. */
static double median(double *v, Py_ssize_t n) {
    qsort(v, (size_t)n, sizeof(double), compare_doubles);
    return n % 2 ? v[n / 2] : (v[n / 2 - 1] + v[n / 2]) / 2.0;
}

static double median_of_range(const double *values, Py_ssize_t from, Py_ssize_t to, double *scratch) {
    memcpy(scratch, values + from, (size_t)(to - from) * sizeof(double));
    return median(scratch, to - from);
}

static double degrees_atan(double slope) { return atan(slope) * (180.0 / M_PI); }

/* Slope and residual sum of squares of the least-squares line z = a + b x from its moments. */
static void line_fit(const double *m, double *slope, double *residual) {
    double n = m[0], sx = m[1], sz = m[2], sxx = m[3], sxz = m[4], szz = m[5];
    if (n < 3) {
        *slope = 0.0, *residual = 0.0;
        return;
    }
    double vxx = sxx - sx * sx / n, vxz = sxz - sx * sz / n, vzz = szz - sz * sz / n;
    if (vxx <= 1e-12) {
        *slope = 0.0, *residual = fmax(vzz, 0.0);
        return;
    }
    double b = vxz / vxx;
    *slope = b, *residual = fmax(vzz - b * vxz, 0.0);
}

/* The break search's line: intercept, slope and residual, with n and vxx floored as numpy's `fit`. */
static void split_fit(const double *m, double *a, double *b, double *r) {
    double n = fmax(m[0], 1.0), sx = m[1], sz = m[2], sxx = m[3], sxz = m[4], szz = m[5];
    double vxx = fmax(sxx - sx * sx / n, 1e-12), vxz = sxz - sx * sz / n;
    *b = vxz / vxx;
    *a = (sz - *b * sx) / n;
    *r = fmax(szz - sz * sz / n - *b * vxz, 0.0);
}

/* The best split of columns [lo, hi) into two lines, if two fit much better than one. */
static int break_in_run(const Profile *p, Py_ssize_t lo, Py_ssize_t hi, double near_side_m, Edge *edge) {
    Py_ssize_t n_side = (Py_ssize_t)nearbyint(MIN_SIDE_M / COLUMN_M);
    if (n_side < 2) n_side = 2;
    Py_ssize_t length = hi - lo;
    if (length < 2 * n_side) return 0;
    double (*cum)[6] = p->cum;
    for (int k = 0; k < 6; k++) cum[0][k] = p->moments[lo][k];
    for (Py_ssize_t i = 1; i < length; i++)
        for (int k = 0; k < 6; k++) cum[i][k] = cum[i - 1][k] + p->moments[lo + i][k];
    const double *total = cum[length - 1];
    const double *col_x = p->col_x;
    Py_ssize_t best = -1;
    double best_two = INFINITY;
    for (Py_ssize_t s = n_side; s <= length - n_side; s++) {
        int span_ok = (col_x[lo + s - 1] - col_x[lo] >= near_side_m - COLUMN_M)
                      && (col_x[hi - 1] - col_x[lo + s] >= MIN_SIDE_M - COLUMN_M);
        if (!span_ok) continue;
        double right[6], a1, b1, r1, a2, b2, r2;
        for (int k = 0; k < 6; k++) right[k] = total[k] - cum[s - 1][k];
        split_fit(cum[s - 1], &a1, &b1, &r1);
        split_fit(right, &a2, &b2, &r2);
        if (r1 + r2 < best_two || best < 0) best_two = r1 + r2, best = s;
    }
    if (best < 0) return 0;
    double right[6], a1, b1, r1, a2, b2, r2, slope_one, r_one;
    for (int k = 0; k < 6; k++) right[k] = total[k] - cum[best - 1][k];
    split_fit(cum[best - 1], &a1, &b1, &r1);
    split_fit(right, &a2, &b2, &r2);
    line_fit(total, &slope_one, &r_one);
    double dof = fmax(total[0] - 4.0, 1.0);
    double f = (r_one - best_two) / fmax(best_two / dof, 1e-12);
    double before = degrees_atan(b1), after = degrees_atan(b2);
    if (f < BREAK_F || fabs(after - before) < MIN_BREAK_DEG) return 0;
    double x_split = 0.5 * (col_x[lo + best - 1] + col_x[lo + best]);
    double gap = (a2 + b2 * x_split) - (a1 + b1 * x_split);
    if (fabs(gap) > MAX_BREAK_GAP_M) return 0;
    double x_meet = b2 != b1 ? (a1 - a2) / (b2 - b1) : x_split;
    if (fabs(x_meet - x_split) > 2 * COLUMN_M * 5) x_meet = x_split;
    *edge = (Edge){x_meet, before, after, 0.0, BREAK};
    return 1;
}

/* An up step's riser: the median x of its face's middle half (range noise moves a face's points
   along their rays, both ways alike). */
static double riser_x(const Profile *p, double x_guess, double z_low, double z_high) {
    double quarter = 0.25 * (z_high - z_low);
    double above = z_low + quarter, below = z_high - quarter;
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < p->n; i++)
        if (p->z[i] > above && p->z[i] < below && fabs(p->x[i] - x_guess) < RISER_SEARCH_M)
            p->scratch[count++] = p->x[i];
    return count >= MIN_FACE_POINTS ? median(p->scratch, count) : x_guess;
}

/* A down step's nosing, whose riser is hidden: where the upper level's points, at the density
   measured inside it, would run out. */
static double nosing_x(const Profile *p, double x_guess, double z_mid) {
    double lo = x_guess - REFINE_FAR_M, hi = x_guess - REFINE_NEAR_M, far = x_guess + REFINE_FAR_M;
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < p->n; i++)
        if (p->z[i] > z_mid && p->x[i] >= lo && p->x[i] < hi) p->scratch[count++] = p->z[i];
    if (count < MIN_FACE_POINTS) return x_guess;
    double top = median(p->scratch, count) - TOP_BAND_M;
    double inside = 0.0, after = 0.0;
    for (Py_ssize_t i = 0; i < p->n; i++) {
        if (!(p->z[i] > z_mid && p->z[i] > top)) continue;
        if (p->x[i] >= lo && p->x[i] < hi) inside += 1.0;
        if (p->x[i] >= hi && p->x[i] < far) after += 1.0;
    }
    double density = inside / (hi - lo);
    return density > 0 ? fmin(hi + after / density, x_guess + COLUMN_M) : x_guess;
}

/* As numpy compares a float32 row with a Python float: in float32. */
static int row_in(const Row *row, Py_ssize_t i, double x_from, double x_to) {
    if (row->is_float) {
        float v = *(const float *)(row->data + i * row->stride);
        return v >= (float)x_from && v < (float)x_to;
    }
    double v = *(const double *)(row->data + i * row->stride);
    return v >= x_from && v < x_to;
}

/* How many of the row's values lie in [x_from, x_to): a loop the compiler vectorises on the
   pipeline's contiguous float32 rows. */
static Py_ssize_t count_inside(const Row *row, Py_ssize_t n, double x_from, double x_to) {
    Py_ssize_t count = 0;
    if (row->is_float && row->stride == sizeof(float)) {
        const float *v = (const float *)row->data, lo = (float)x_from, hi = (float)x_to;
        for (Py_ssize_t i = 0; i < n; i++) count += (v[i] >= lo) & (v[i] < hi);
        return count;
    }
    for (Py_ssize_t i = 0; i < n; i++) count += row_in(row, i, x_from, x_to);
    return count;
}

/* Every `stride`-th point whose x lies in [x_from, x_to), in order, into the profile. Returns the
   index of the first such point whose z is not finite, or -1. */
static Py_ssize_t select_points(const Row *xs, const Row *zs, Py_ssize_t n, double x_from, double x_to, Py_ssize_t stride,
                          Profile *p) {
    double *restrict x = p->x, *restrict z = p->z;
    Py_ssize_t kept = 0, skip = 0;
    if (xs->is_float && zs->is_float && xs->stride == sizeof(float) && zs->stride == sizeof(float)) {
        const float *xv = (const float *)xs->data, *zv = (const float *)zs->data, lo = (float)x_from, hi = (float)x_to;
        for (Py_ssize_t i = 0; i < n; i++) {
            if (!(xv[i] >= lo && xv[i] < hi) || skip-- > 0) continue;
            if (!isfinite(zv[i])) return i;
            x[kept] = xv[i], z[kept] = zv[i], kept++;
            skip = stride - 1;
        }
    } else {
        for (Py_ssize_t i = 0; i < n; i++) {
            if (!row_in(xs, i, x_from, x_to) || skip-- > 0) continue;
            x[kept] = row_at(xs, i), z[kept] = row_at(zs, i);
            if (!isfinite(z[kept])) return i;
            kept++;
            skip = stride - 1;
        }
    }
    p->n = kept;
    return -1;
}

/* The profile's columns from the kept points: counts, lowest points, surface moments. Returns the
   filled columns' count, or -1 if memory ran out. */
static Py_ssize_t build_columns(Profile *p, double x_from) {
    Py_ssize_t n = p->n, n_cols = 0;
    Py_ssize_t *col = PyMem_Malloc((size_t)n * sizeof(Py_ssize_t));
    if (col == NULL) return -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        col[i] = (Py_ssize_t)((p->x[i] - x_from) * (1.0 / COLUMN_M));
        if (col[i] + 1 > n_cols) n_cols = col[i] + 1;
    }
    double *lowest_all = PyMem_Malloc((size_t)n_cols * sizeof(double));
    double (*sums)[6] = PyMem_Calloc((size_t)n_cols, sizeof(*sums));
    double *filled_lowest = PyMem_Malloc((size_t)n_cols * sizeof(double));
    p->lowest = PyMem_Malloc((size_t)n_cols * sizeof(double));
    p->moments = PyMem_Malloc((size_t)n_cols * sizeof(*p->moments));
    p->cum = PyMem_Malloc((size_t)n_cols * sizeof(*p->cum));
    p->col_x = PyMem_Malloc((size_t)n_cols * sizeof(double));
    Py_ssize_t filled = -1;
    if (!lowest_all || !sums || !filled_lowest || !p->lowest || !p->moments || !p->cum || !p->col_x) goto done;
    for (Py_ssize_t c = 0; c < n_cols; c++) lowest_all[c] = INFINITY;
    /* Points in raster order mostly fall in the column of the point before: sum each stretch of
       one column in registers (still in point order, as np.bincount adds) instead of through memory. */
    for (Py_ssize_t i = 0; i < n;) {
        Py_ssize_t c = col[i];
        double *m = sums[c], m0 = m[0], m1 = m[1], m2 = m[2], m3 = m[3], m4 = m[4], m5 = m[5], low = lowest_all[c];
        for (; i < n && col[i] == c; i++) {
            double x = p->x[i], z = p->z[i];
            m0 += 1.0, m1 += x, m2 += z, m3 += x * x, m4 += x * z, m5 += z * z;
            if (z < low) low = z;
        }
        m[0] = m0, m[1] = m1, m[2] = m2, m[3] = m3, m[4] = m4, m[5] = m5, lowest_all[c] = low;
    }
    filled = 0;
    for (Py_ssize_t c = 0; c < n_cols; c++) {
        double *m = sums[c];
        if (m[0] < MIN_COLUMN_POINTS) continue;
        filled_lowest[filled] = lowest_all[c];
        /* Lines are fitted to surfaces only: a riser face's column would tilt its tread's line. */
        double spread = m[5] / m[0] - (m[2] / m[0]) * (m[2] / m[0]);
        int surface = spread <= MAX_SURFACE_SD_M * MAX_SURFACE_SD_M;
        for (int k = 0; k < 6; k++) p->moments[filled][k] = surface ? m[k] : 0.0;
        p->col_x[filled] = x_from + ((double)c + 0.5) * COLUMN_M;
        filled++;
    }
    running_median5(filled_lowest, filled, p->lowest);
done:
    PyMem_Free(col);
    PyMem_Free(lowest_all);
    PyMem_Free(sums);
    PyMem_Free(filled_lowest);
    return filled;
}

/* Levels of the lowest-point profile: runs of >= MIN_RUN_COLUMNS columns between steps, a stray
   column's split mended. `runs` holds (start, end) pairs; returns how many. */
static Py_ssize_t find_runs(const Profile *p, Py_ssize_t *runs) {
    Py_ssize_t count = 0, start = 0, n = p->n_filled;
    for (Py_ssize_t i = 0; i < n; i++) {
        int is_bound = i == n - 1 || fabs(p->lowest[i + 1] - p->lowest[i]) >= STEP_M;
        if (!is_bound) continue;
        Py_ssize_t end = i + 1;
        if (end - start >= MIN_RUN_COLUMNS) {
            if (count && fabs(p->lowest[start] - p->lowest[runs[2 * count - 1] - 1]) < STEP_M) {
                runs[2 * count - 1] = end;
            } else {
                runs[2 * count] = start, runs[2 * count + 1] = end;
                count++;
            }
        }
        start = end;
    }
    return count;
}

static double run_slope_deg(const Profile *p, Py_ssize_t a, Py_ssize_t b) {
    double m[6], slope, residual;
    for (int k = 0; k < 6; k++) m[k] = p->moments[a][k];
    for (Py_ssize_t i = a + 1; i < b; i++)
        for (int k = 0; k < 6; k++) m[k] += p->moments[i][k];
    line_fit(m, &slope, &residual);
    return degrees_atan(slope);
}

/* The edges between the runs (steps) and within them (slope breaks), nearest first. */
static Py_ssize_t runs_to_edges(const Profile *p, const Py_ssize_t *runs, Py_ssize_t n_runs, Edge *edges) {
    Py_ssize_t count = 0;
    double previous_slope = 0.0;
    for (Py_ssize_t i = 0; i < n_runs; i++) {
        Py_ssize_t a = runs[2 * i], b = runs[2 * i + 1];
        double slope = run_slope_deg(p, a, b);
        if (i > 0) {
            Py_ssize_t pa = runs[2 * i - 2], pb = runs[2 * i - 1];
            double z_before = median_of_range(p->lowest, pb - 3 > pa ? pb - 3 : pa, pb, p->scratch);
            double rise = median_of_range(p->lowest, a, b < a + 3 ? b : a + 3, p->scratch) - z_before;
            Edge edge = {0.0, previous_slope, slope, rise, rise > 0 ? STEP_UP : STEP_DOWN};
            if (rise > 0)  /* a riser stands where the higher level starts */
                edge.x = riser_x(p, 0.5 * (p->col_x[pb - 1] + p->col_x[a]), z_before, z_before + rise);
            else  /* the upper level's nosing; the riser below it is hidden */
                edge.x = nosing_x(p, p->col_x[pb - 1] + 0.5 * COLUMN_M, z_before + 0.5 * rise);
            edges[count++] = edge;
        }
        if (break_in_run(p, a, b, i == 0 ? MIN_NEAR_SIDE_M : MIN_SIDE_M, &edges[count])) count++;
        previous_slope = slope;
    }
    return count;
}

static PyObject *edges_tuple(const Profile *p, const Edge *edges, Py_ssize_t count) {
    PyObject *items = PyTuple_New(count);
    if (items == NULL) return NULL;
    for (Py_ssize_t i = 0; i < count; i++) {
        const Edge *e = &edges[i];
        PyObject *item = Py_BuildValue("(diddd)", e->x, e->kind, e->before, e->after, e->rise);
        if (item == NULL) {
            Py_DECREF(items);
            return NULL;
        }
        PyTuple_SET_ITEM(items, i, item);
    }
    double near = p->col_x[0] - 0.5 * COLUMN_M, far = p->col_x[p->n_filled - 1] + 0.5 * COLUMN_M;
    return Py_BuildValue("(ddN)", near, far, items);
}

/* The search on the kept points; Py_None where too few columns are filled for two levels. */
static PyObject *search(Profile *p, double x_from) {
    if (p->n < MIN_COLUMN_POINTS * MIN_RUN_COLUMNS) Py_RETURN_NONE;
    p->n_filled = build_columns(p, x_from);
    if (p->n_filled < 0) return PyErr_NoMemory();
    if (p->n_filled < 2 * MIN_RUN_COLUMNS) Py_RETURN_NONE;
    Py_ssize_t *runs = PyMem_Malloc((size_t)p->n_filled * 2 * sizeof(Py_ssize_t));
    Edge *edges = PyMem_Malloc((size_t)p->n_filled * 2 * sizeof(Edge));
    PyObject *result = NULL;
    if (runs == NULL || edges == NULL) {
        PyErr_NoMemory();
    } else {
        Py_ssize_t n_runs = find_runs(p, runs);
        if (n_runs == 0) {
            result = Py_NewRef(Py_None);
        } else {
            result = edges_tuple(p, edges, runs_to_edges(p, runs, n_runs, edges));
        }
    }
    PyMem_Free(runs);
    PyMem_Free(edges);
    return result;
}

static PyObject *find_edges(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_Format(PyExc_TypeError, "find_edges takes 4 arguments (x, z, x_from, x_to), got %zd", nargs);
        return NULL;
    }
    double x_from = PyFloat_AsDouble(args[2]), x_to = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    if (!(isfinite(x_from) && isfinite(x_to) && x_to > x_from)) {
        PyErr_Format(PyExc_ValueError, "find_edges: need finite x_from < x_to, got %R and %R", args[2], args[3]);
        return NULL;
    }
    Py_buffer xv, zv;
    Row xs, zs;
    if (get_row(args[0], &xv, &xs, "find_edges", "x") < 0) return NULL;
    if (get_row(args[1], &zv, &zs, "find_edges", "z") < 0) {
        PyBuffer_Release(&xv);
        return NULL;
    }
    PyObject *result = NULL;
    Profile p = {0};
    Py_ssize_t n_all = xv.shape[0];
    if (zv.shape[0] != n_all) {
        PyErr_Format(PyExc_ValueError, "find_edges: x has %zd values, z %zd", n_all, zv.shape[0]);
        goto done;
    }
    Py_ssize_t inside = count_inside(&xs, n_all, x_from, x_to);
    /* Near the camera the slab holds several times the points a 2 cm column needs: an even stride
       over the raster order thins them uniformly. */
    Py_ssize_t stride = inside > MAX_POINTS ? (inside + MAX_POINTS - 1) / MAX_POINTS : 1;
    Py_ssize_t room = inside > 0 ? (inside + stride - 1) / stride : 1;
    p.x = PyMem_Malloc((size_t)room * sizeof(double));
    p.z = PyMem_Malloc((size_t)room * sizeof(double));
    p.scratch = PyMem_Malloc((size_t)room * sizeof(double));
    if (p.x == NULL || p.z == NULL || p.scratch == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Py_ssize_t bad = select_points(&xs, &zs, n_all, x_from, x_to, stride, &p);
    if (bad >= 0) {
        PyErr_Format(PyExc_ValueError, "find_edges: z[%zd] is not finite (a NaN or infinite height)", bad);
        goto done;
    }
    result = search(&p, x_from);
done:
    PyMem_Free(p.x);
    PyMem_Free(p.z);
    PyMem_Free(p.scratch);
    PyMem_Free(p.lowest);
    PyMem_Free(p.moments);
    PyMem_Free(p.cum);
    PyMem_Free(p.col_x);
    PyBuffer_Release(&xv);
    PyBuffer_Release(&zv);
    return result;
}

static PyMethodDef methods[] = {
    {"find_edges", (PyCFunction)(void (*)(void))find_edges, METH_FASTCALL,
     "find_edges(x, z, x_from, x_to) -> None | (near_m, far_m, ((x_m, kind, before_deg, after_deg, rise_m), ...))"},
    {NULL, NULL, 0, NULL},
};

static int add_constants(PyObject *module) {
    struct { const char *name; double value; } constants[] = {
        {"COLUMN_M", COLUMN_M}, {"STEP_M", STEP_M}, {"MIN_BREAK_DEG", MIN_BREAK_DEG},
        {"MAX_SURFACE_SD_M", MAX_SURFACE_SD_M}, {"MIN_SIDE_M", MIN_SIDE_M}, {"MIN_NEAR_SIDE_M", MIN_NEAR_SIDE_M},
        {"MAX_BREAK_GAP_M", MAX_BREAK_GAP_M}, {"REFINE_NEAR_M", REFINE_NEAR_M}, {"REFINE_FAR_M", REFINE_FAR_M},
        {"RISER_SEARCH_M", RISER_SEARCH_M}, {"TOP_BAND_M", TOP_BAND_M}, {"BREAK_F", BREAK_F},
    };
    for (size_t i = 0; i < sizeof(constants) / sizeof(constants[0]); i++)
        if (PyModule_AddObject(module, constants[i].name, PyFloat_FromDouble(constants[i].value)) < 0) return -1;
    if (PyModule_AddIntConstant(module, "MIN_RUN_COLUMNS", MIN_RUN_COLUMNS) < 0) return -1;
    if (PyModule_AddIntConstant(module, "MIN_COLUMN_POINTS", MIN_COLUMN_POINTS) < 0) return -1;
    if (PyModule_AddIntConstant(module, "MAX_POINTS", MAX_POINTS) < 0) return -1;
    if (PyModule_AddIntConstant(module, "MIN_FACE_POINTS", MIN_FACE_POINTS) < 0) return -1;
    return 0;
}

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_edges", "The change-point edge search, compiled (see change_point.py).", -1, methods,
};

PyMODINIT_FUNC PyInit__edges(void) {
    PyObject *module = PyModule_Create(&module_def);
    if (module != NULL && add_constants(module) < 0) Py_CLEAR(module);
    return module;
}
