/* The unknown answer's window shape (unknown.window_shape) in one compiled pass (issue 13: the
stages without the CNN <= 0.35 ms; the numpy form took ~0.13 ms per frame in ~60 small calls).

The same algorithm as the numpy form, frozen in efrs_service/benchmarks/reference_shape.py as
the tests' oracle, in the same floating-point order, so that both agree to the last bit: the
points' grid indices in float32 as numpy computes them on float32 rows, heights and spans in
double as numpy does on integer rows times a Python float. A column's lowest and highest
occupied rows need no grid: its minimum and maximum row index.

window_shape(x, z, beyond_x, beyond_z, beyond_after, beyond_to) -> (extent_m, tallest_face_m, floor_depth_m,
                                                                    fall_after_rise_m, single_step_m, levels)
x, z: the window's points (N >= 1); beyond_x, beyond_z: points of which those with
beyond_after < x <= beyond_to (compared as numpy compares the row with a Python float) carry the
profile on: the whole slab and the window's far end, or points already chosen and +-inf. The
chosen must lie no nearer than the window's nearest point. 1-D float32 or float64 buffers, any
stride; the window's points and every beyond candidate finite.
*/
#include "_profile.h"

#define COLUMN_M 0.02
#define ROW_M 0.01
#define MAX_POINTS 2000
#define MAX_BEYOND_POINTS 1000
#define MIN_COLUMN_POINTS 3
#define NEAR_M 0.05
#define MIN_LEVEL_COLUMNS 3
#define DROP_COLUMNS 3
#define STEP_M 0.05

typedef struct {
    Row x, z;
    Py_ssize_t n, step; /* points, and the thinning stride over them */
} Points;

/* numpy's even stride over the raster order: every ceil(n / most)-th point once n > most. */
static Points thinned(Row x, Row z, Py_ssize_t n, Py_ssize_t most) {
    Py_ssize_t step = n > most ? (n + most - 1) / most : 1;
    return (Points){x, z, (n + step - 1) / step, step};
}

/* As numpy casts a row to float32 (ascontiguousarray / astype). */
static float at32(const Row *row, Py_ssize_t i) {
    const char *item = row->data + i * row->stride;
    return row->is_float ? *(const float *)item : (float)*(const double *)item;
}

/* As numpy compares a row with a Python float: a float32 row in float32. */
static int in_range(const Row *row, Py_ssize_t i, double after, double to) {
    if (row->is_float) {
        float v = *(const float *)(row->data + i * row->stride);
        return v > (float)after && v <= (float)to;
    }
    double v = *(const double *)(row->data + i * row->stride);
    return v > after && v <= to;
}

/* The beyond candidates in (after, to], thinned as the numpy form thins the selection, as float32
   (x, z) pairs into `out` (room for MAX_BEYOND_POINTS). Returns their count, or -1 with an error. */
static Py_ssize_t select_beyond(const Row *x, const Row *z, Py_ssize_t m, double after, double to, float *out) {
    Py_ssize_t chosen = 0;
    int finite = 1;
    if (x->is_float && z->is_float) { /* the pipeline's slab rows: one plain pass, no branch a point */
        const float low = (float)after, high = (float)to;
        for (Py_ssize_t i = 0; i < m; i++) {
            float xi = *(const float *)(x->data + i * x->stride), zi = *(const float *)(z->data + i * z->stride);
            finite &= isfinite(xi) && isfinite(zi);
            chosen += xi > low && xi <= high;
        }
    } else {
        for (Py_ssize_t i = 0; i < m; i++) {
            finite &= isfinite(row_at(x, i)) && isfinite(row_at(z, i));
            chosen += in_range(x, i, after, to);
        }
    }
    if (!finite) {
        Py_ssize_t i = 0;
        while (isfinite(row_at(x, i)) && isfinite(row_at(z, i))) i++;
        PyErr_Format(PyExc_ValueError, "window_shape: beyond point %zd is not finite", i);
        return -1;
    }
    Py_ssize_t step = chosen > MAX_BEYOND_POINTS ? (chosen + MAX_BEYOND_POINTS - 1) / MAX_BEYOND_POINTS : 1;
    Py_ssize_t kept = 0, seen = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        if (!in_range(x, i, after, to)) continue;
        if (seen++ % step == 0) out[2 * kept] = at32(x, i), out[2 * kept + 1] = at32(z, i), kept++;
    }
    return kept;
}

typedef struct {
    Py_ssize_t *count, *bottom, *top;
    double *lowest, *profile, *column_x;
} Columns;

static void free_columns(Columns *c) {
    PyMem_Free(c->count), PyMem_Free(c->bottom), PyMem_Free(c->top);
    PyMem_Free(c->lowest), PyMem_Free(c->profile), PyMem_Free(c->column_x);
}

/* unknown._levels: how many levels the longest run of steps one way climbs or descends, and, for
   exactly two levels, how far the far one runs. */
static void levels_of(const double *lowest, const double *column_x, Py_ssize_t n, Py_ssize_t *runs, long *levels,
                      double *single) {
    *single = 0.0;
    if (n < 2) {
        *levels = (long)n;
        return;
    }
    Py_ssize_t n_runs = 0, start = 0;
    for (Py_ssize_t end = 1; end <= n; end++) {
        if (end < n && !(fabs(lowest[end] - lowest[end - 1]) >= STEP_M)) continue;
        if (end - start >= MIN_LEVEL_COLUMNS) {
            if (n_runs && fabs(lowest[start] - lowest[runs[2 * n_runs - 1] - 1]) < STEP_M)
                runs[2 * n_runs - 1] = end; /* one surface, split by a stray column */
            else
                runs[2 * n_runs] = start, runs[2 * n_runs + 1] = end, n_runs++;
        }
        start = end;
    }
    if (n_runs < 2) {
        *levels = (long)n_runs;
        return;
    }
    long longest = 1, chain = 1;
    int before = lowest[runs[2]] > lowest[runs[1] - 1];
    for (Py_ssize_t k = 2; k < n_runs; k++) {
        int after = lowest[runs[2 * k]] > lowest[runs[2 * k - 1] - 1];
        chain = after == before ? chain + 1 : 1;
        longest = chain > longest ? chain : longest;
        before = after;
    }
    if (n_runs == 2) *single = column_x[n - 1] - column_x[runs[2]];
    *levels = longest + 1;
}

/* The i-th point of the window's (thinned) points followed by the beyond points, as float32. */
static void point_at(const Points *window, const float *beyond, Py_ssize_t i, float *x, float *z) {
    if (i < window->n) {
        *x = at32(&window->x, i * window->step), *z = at32(&window->z, i * window->step);
    } else {
        *x = beyond[2 * (i - window->n)], *z = beyond[2 * (i - window->n) + 1];
    }
}

static PyObject *shape(const Points *window, const float *beyond, Py_ssize_t n_beyond) {
    const float column_scale = (float)(1.0 / COLUMN_M), row_scale = (float)(1.0 / ROW_M);
    float x0 = INFINITY, z0 = INFINITY, x_far = -INFINITY, z_low = INFINITY;
    double x_far_raw = -INFINITY; /* the window's farthest x in its own precision, for the extent */
    for (Py_ssize_t i = 0; i < window->n; i++) {
        Py_ssize_t at = i * window->step;
        float x = at32(&window->x, at), z = at32(&window->z, at);
        double raw = row_at(&window->x, at);
        if (!isfinite(raw) || !isfinite(row_at(&window->z, at))) {
            PyErr_Format(PyExc_ValueError, "window_shape: window point %zd is not finite", at);
            return NULL;
        }
        /* comparisons, not fminf / fmaxf (library calls on x86-64's baseline): the same for finite points */
        x0 = x < x0 ? x : x0, z0 = z < z0 ? z : z0, x_far = x > x_far ? x : x_far;
        x_far_raw = raw > x_far_raw ? raw : x_far_raw;
    }
    z_low = z0;
    for (Py_ssize_t i = 0; i < n_beyond; i++) {
        if (beyond[2 * i] < x0) {
            PyErr_SetString(PyExc_ValueError, "window_shape: a beyond point is nearer than the window's nearest point");
            return NULL;
        }
        z_low = beyond[2 * i + 1] < z_low ? beyond[2 * i + 1] : z_low;
    }
    Py_ssize_t window_cols = (Py_ssize_t)(((double)x_far - (double)x0) * (1.0 / COLUMN_M)) + 1;
    Py_ssize_t n_cols = 0, n_rows = 0;
    for (Py_ssize_t i = 0; i < window->n + n_beyond; i++) {
        float x, z;
        point_at(window, beyond, i, &x, &z);
        Py_ssize_t column = (Py_ssize_t)((x - x0) * column_scale);
        Py_ssize_t row = (Py_ssize_t)((z - z_low) * row_scale);
        n_cols = column + 1 > n_cols ? column + 1 : n_cols, n_rows = row + 1 > n_rows ? row + 1 : n_rows;
    }
    Columns c = {0};
    Py_ssize_t *runs = NULL;
    PyObject *result = NULL;
    c.count = PyMem_Calloc((size_t)n_cols, sizeof(Py_ssize_t));
    c.bottom = PyMem_Malloc((size_t)n_cols * sizeof(Py_ssize_t));
    c.top = PyMem_Malloc((size_t)n_cols * sizeof(Py_ssize_t));
    c.lowest = PyMem_Malloc((size_t)n_cols * sizeof(double));
    c.profile = PyMem_Malloc((size_t)n_cols * sizeof(double));
    c.column_x = PyMem_Malloc((size_t)n_cols * sizeof(double));
    runs = PyMem_Malloc((size_t)(n_cols + 1) * sizeof(Py_ssize_t));
    if (!c.count || !c.bottom || !c.top || !c.lowest || !c.profile || !c.column_x || !runs) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t k = 0; k < n_cols; k++) c.bottom[k] = n_rows, c.top[k] = -1;
    for (Py_ssize_t i = 0; i < window->n + n_beyond; i++) {
        float x, z;
        point_at(window, beyond, i, &x, &z);
        Py_ssize_t column = (Py_ssize_t)((x - x0) * column_scale);
        Py_ssize_t row = (Py_ssize_t)((z - z_low) * row_scale);
        c.count[column]++;
        c.bottom[column] = row < c.bottom[column] ? row : c.bottom[column];
        c.top[column] = row > c.top[column] ? row : c.top[column];
    }
    double tallest = 0.0;
    Py_ssize_t n_filled = 0;
    for (Py_ssize_t k = 0; k < n_cols; k++) {
        if (c.count[k] < MIN_COLUMN_POINTS) continue;
        if (k < window_cols) tallest = fmax(tallest, (double)(c.top[k] - c.bottom[k]) * ROW_M);
        c.lowest[n_filled] = (double)z_low + (double)c.bottom[k] * ROW_M;
        c.column_x[n_filled++] = (double)k * COLUMN_M;
    }
    /* The lowest points of the nearest columns: the floor under the next step (or the window's
       lowest point when no column is filled). */
    Py_ssize_t n_near = (Py_ssize_t)nearbyint(NEAR_M / COLUMN_M); /* Python's round: half to even */
    n_near = n_near < 1 ? 1 : n_near;
    double floor_depth;
    if (n_filled) {
        Py_ssize_t m = n_near < n_filled ? n_near : n_filled;
        double sum = 0.0;
        for (Py_ssize_t k = 0; k < m; k++) sum += c.lowest[k];
        floor_depth = -(sum / (double)m);
    } else {
        floor_depth = -(double)z0;
    }
    running_median5(c.lowest, n_filled, c.profile);
    double fall = 0.0, highest = -INFINITY;
    int any_drop = 0;
    for (Py_ssize_t k = 0; n_filled > 1 && k < n_filled; k++) {
        highest = fmax(highest, c.profile[k]);
        if (!(highest - c.profile[0] >= STEP_M)) continue;
        double recent = c.profile[k];
        for (Py_ssize_t lag = 1; lag <= DROP_COLUMNS && lag <= k; lag++) recent = fmax(recent, c.profile[k - lag]);
        double drop = recent - c.profile[k];
        fall = any_drop ? fmax(fall, drop) : drop, any_drop = 1;
    }
    long levels;
    double single;
    levels_of(c.profile, c.column_x, n_filled, runs, &levels, &single);
    result = Py_BuildValue("(dddddl)", x_far_raw - (double)x0, tallest, floor_depth, fall, single, levels);
done:
    free_columns(&c);
    PyMem_Free(runs);
    return result;
}

static PyObject *window_shape(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_Format(PyExc_TypeError, "window_shape takes 6 arguments (x, z, beyond_x, beyond_z, beyond_after, "
                     "beyond_to), got %zd", nargs);
        return NULL;
    }
    double after = PyFloat_AsDouble(args[4]), to = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer views[4];
    Row rows[4];
    static const char *names[4] = {"x", "z", "beyond_x", "beyond_z"};
    int held = 0;
    PyObject *result = NULL;
    for (; held < 4; held++)
        if (get_row(args[held], &views[held], &rows[held], "window_shape", names[held]) < 0) goto done;
    Py_ssize_t n = views[0].shape[0], m = views[2].shape[0];
    if (views[1].shape[0] != n || views[3].shape[0] != m || n == 0) {
        PyErr_Format(PyExc_ValueError, "window_shape: x and z need the same number (>= 1) of values, and beyond_x "
                     "and beyond_z the same number; got %zd, %zd, %zd, %zd", n, views[1].shape[0], m, views[3].shape[0]);
        goto done;
    }
    Points window = thinned(rows[0], rows[1], n, MAX_POINTS);
    float beyond[2 * MAX_BEYOND_POINTS];
    Py_ssize_t n_beyond = select_beyond(&rows[2], &rows[3], m, after, to, beyond);
    if (n_beyond >= 0) result = shape(&window, beyond, n_beyond);
done:
    while (held-- > 0) PyBuffer_Release(&views[held]);
    return result;
}

/* mount_refine's line through the window's near part: the points with x < min(x) + near_m, their
   count and x extent, and the least-squares line z = a + slope x through them with its residual's
   rms, in double from the rows' own values, as the numpy form did (sums in another order: equal
   to ~1e-12, not to the bit). One pass for the minimum, one for the means and extent, one for
   the line, one for the residual: no temporaries. */
static PyObject *near_line(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "near_line takes 3 arguments (x, z, near_m), got %zd", nargs);
        return NULL;
    }
    double near_m = PyFloat_AsDouble(args[2]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer xv, zv;
    Row xs, zs;
    if (get_row(args[0], &xv, &xs, "near_line", "x") < 0) return NULL;
    if (get_row(args[1], &zv, &zs, "near_line", "z") < 0) {
        PyBuffer_Release(&xv);
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t n = xv.shape[0];
    if (zv.shape[0] != n || n == 0) {
        PyErr_Format(PyExc_ValueError, "near_line: x and z need the same number (>= 1) of values, got %zd and %zd", n,
                     zv.shape[0]);
        goto done;
    }
    double x_min = INFINITY;
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = row_at(&xs, i);
        if (!isfinite(x) || !isfinite(row_at(&zs, i))) {
            PyErr_Format(PyExc_ValueError, "near_line: point %zd is not finite", i);
            goto done;
        }
        x_min = x < x_min ? x : x_min;
    }
    double limit = x_min + near_m, sum_x = 0.0, sum_z = 0.0, x_max = -INFINITY;
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = row_at(&xs, i);
        if (!(x < limit)) continue;
        sum_x += x, sum_z += row_at(&zs, i), x_max = x > x_max ? x : x_max, count++;
    }
    double mean_x = sum_x / (double)count, mean_z = sum_z / (double)count, sxx = 0.0, sxz = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = row_at(&xs, i);
        if (!(x < limit)) continue;
        double dx = x - mean_x;
        sxx += dx * dx, sxz += dx * (row_at(&zs, i) - mean_z);
    }
    double slope = sxx > 0.0 ? sxz / sxx : 0.0, sum_sq = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double x = row_at(&xs, i);
        if (!(x < limit)) continue;
        double residual = (row_at(&zs, i) - mean_z) - slope * (x - mean_x);
        sum_sq += residual * residual;
    }
    result = Py_BuildValue("(ndddd)", count, x_max - x_min, sxx, slope, sqrt(sum_sq / (double)count));
done:
    PyBuffer_Release(&xv);
    PyBuffer_Release(&zv);
    return result;
}

/* Stage 5's slope (slope.slope_deg): the least-squares line of z on x through every point, in
   degrees, or None when x does not vary (sxx < 1e-9) or there are fewer than 2 points. In double
   from the rows' own values, as the numpy form; the sums run in order, where numpy's are pairwise
   and BLAS's: equal to ~1e-12 degrees. Two passes, no copy of the window. */
static PyObject *line_slope(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "line_slope takes 2 arguments (x, z), got %zd", nargs);
        return NULL;
    }
    Py_buffer xv, zv;
    Row xs, zs;
    if (get_row(args[0], &xv, &xs, "line_slope", "x") < 0) return NULL;
    if (get_row(args[1], &zv, &zs, "line_slope", "z") < 0) {
        PyBuffer_Release(&xv);
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t n = xv.shape[0];
    if (zv.shape[0] != n) {
        PyErr_Format(PyExc_ValueError, "line_slope: x and z need the same number of values, got %zd and %zd", n,
                     zv.shape[0]);
        goto done;
    }
    if (n < 2) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    double sum_x = 0.0, sum_z = 0.0, sxx = 0.0, sxz = 0.0, mean_x, mean_z;
    if (xs.is_float && zs.is_float) {
        /* The pipeline's windows: float32 rows, four sums of each in flight (one would wait on
           each add's latency in turn). */
        const char *xb = xs.data, *zb = zs.data;
        double ax[4] = {0}, az[4] = {0}, axx[4] = {0}, axz[4] = {0};
#define X_AT(i) ((double)*(const float *)(xb + (i) * xs.stride))
#define Z_AT(i) ((double)*(const float *)(zb + (i) * zs.stride))
        Py_ssize_t i = 0;
        for (; i + 4 <= n; i += 4)
            for (int k = 0; k < 4; k++) ax[k] += X_AT(i + k), az[k] += Z_AT(i + k);
        for (; i < n; i++) ax[0] += X_AT(i), az[0] += Z_AT(i);
        mean_x = ((ax[0] + ax[1]) + (ax[2] + ax[3])) / (double)n, mean_z = ((az[0] + az[1]) + (az[2] + az[3])) / (double)n;
        for (i = 0; i + 4 <= n; i += 4)
            for (int k = 0; k < 4; k++) {
                double dx = X_AT(i + k) - mean_x;
                axx[k] += dx * dx, axz[k] += dx * (Z_AT(i + k) - mean_z);
            }
        for (; i < n; i++) {
            double dx = X_AT(i) - mean_x;
            axx[0] += dx * dx, axz[0] += dx * (Z_AT(i) - mean_z);
        }
#undef X_AT
#undef Z_AT
        sxx = (axx[0] + axx[1]) + (axx[2] + axx[3]), sxz = (axz[0] + axz[1]) + (axz[2] + axz[3]);
    } else {
        for (Py_ssize_t i = 0; i < n; i++) sum_x += row_at(&xs, i), sum_z += row_at(&zs, i);
        mean_x = sum_x / (double)n, mean_z = sum_z / (double)n;
        for (Py_ssize_t i = 0; i < n; i++) {
            double dx = row_at(&xs, i) - mean_x;
            sxx += dx * dx, sxz += dx * (row_at(&zs, i) - mean_z);
        }
    }
    if (!isfinite(sxx) || !isfinite(sxz)) {
        PyErr_SetString(PyExc_ValueError, "line_slope: the points are not all finite");
        goto done;
    }
    result = sxx < 1e-9 ? Py_NewRef(Py_None) : PyFloat_FromDouble(atan(sxz / sxx) * (180.0 / Py_MATH_PI));
done:
    PyBuffer_Release(&xv);
    PyBuffer_Release(&zv);
    return result;
}

static PyMethodDef methods[] = {
    {"line_slope", (PyCFunction)(void (*)(void))line_slope, METH_FASTCALL,
     "line_slope(x, z) -> degrees of the least-squares line z(x), or None"},
    {"window_shape", (PyCFunction)(void (*)(void))window_shape, METH_FASTCALL,
     "window_shape(x, z, beyond_x, beyond_z, beyond_after, beyond_to) -> (extent_m, tallest_face_m, floor_depth_m, "
     "fall_after_rise_m, single_step_m, levels)"},
    {"near_line", (PyCFunction)(void (*)(void))near_line, METH_FASTCALL,
     "near_line(x, z, near_m) -> (count, extent_m, sxx, slope, rms_m)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_shape", "The unknown answer's window shape, compiled (see unknown.window_shape).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__shape(void) { return PyModule_Create(&module_def); }
