/* The per-frame kernels of stages 1-3, compiled.

Stages 1 and 2 in one pass over the frame (issue 13: align + slab <= 0.15 ms): each confident
pixel's ground y from one row of the rotation, the slab test, the flying-pixel test on its
depth neighbours, the range test, then its ground x and z, written in raster order.

The numpy and OpenCV form this replaced took ~0.2 ms in ~15 passes over the frame with a
full-frame temporary per pass; this reads each pixel once, and a depth neighbour only for the
slab's few pixels. It computes in float32 as that form does (cv2.transform, cv2.absdiff, the
float32 limit), so both agree to float32 rounding; tests/test_stage_speed_equivalence.py holds
the two to the frozen reference on clean, damaged and oddly shaped frames.

slab_rows(points, confidence, rotation, half_width_m, max_range_m, flying_pixel_jump, out) -> (n, measured)
  points: (H, W, 3) float32, C-contiguous; confidence: (H, W) uint8, C-contiguous (0 = invalid);
  rotation: 9 float32, row-major (ground = R @ camera); out: float32, C-contiguous, room for
  2 * H * W values: x goes to out[0:n], z to out[H*W : H*W + n].
  n: slab points written; measured: confident pixels whose point is finite.

Stage 3 in three passes over the slab (issue 13: window + image <= 0.05 ms): the window's corner,
its points and its binary image (eqs. 3-4), as projection.window_image defines them.

numpy needed a dozen whole-slab temporaries for the same (masks, indices, a flat index, a
selection per row). Arithmetic is float32, as numpy does it on float32 rows with Python floats:
the corner comparisons, and (x - x_min) / pixel_m before truncation to a pixel index.

window_rows(x, z, window_m, pixel_m, image, points_out) -> (k, x_min, z_min, x_far)
  x, z: the slab's rows, 1-D float32, C-contiguous, N >= 1 values, all finite;
  image: (size, size) uint8, C-contiguous, zeroed by the caller, written here;
  points_out: float32, C-contiguous, room for 2 * N values: the window's k points as (x, z) pairs.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <string.h>

typedef struct {
    Py_buffer view;
    int held;
} Held;

static void release(Held *held) {
    if (held->held) PyBuffer_Release(&held->view);
    held->held = 0;
}

/* `object`'s buffer, C-contiguous, of `format` (one struct character) and `ndim` dimensions (any
   for -1); `function` and `name` say in the error which argument of what was wrong. */
static int take(PyObject *object, Held *held, int writable, const char *format, int ndim, const char *function,
                const char *name) {
    const char *type = format[0] == 'f' ? "float32" : "uint8";
    if (!PyObject_CheckBuffer(object)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a C-contiguous %s array, got %.100s", function, name, type,
                     Py_TYPE(object)->tp_name);
        return -1;
    }
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(object, &held->view, flags) < 0) return -1;
    held->held = 1;
    const char *got = held->view.format ? held->view.format : "B";
    if (*got == '<' || *got == '=' || *got == '@') got++;
    if (strcmp(got, format) != 0 || (ndim >= 0 && held->view.ndim != ndim)) {
        if (ndim >= 0)
            PyErr_Format(PyExc_TypeError, "%s: %s must be a %d-D %s array, got %d-D format '%s'", function, name, ndim,
                         type, held->view.ndim, held->view.format);
        else
            PyErr_Format(PyExc_TypeError, "%s: %s must be a %s array, got format '%s'", function, name, type,
                         held->view.format);
        release(held);
        return -1;
    }
    return 0;
}

/* A mixed-depth pixel at a depth edge differs from both neighbours along one image axis by more
   than `jump` of its depth; a neighbour of depth 0 (invalid) is no evidence, and a NaN fails
   every comparison, as in benchmarks/reference.py's flying_pixels. */
static int is_flying(const float *points, Py_ssize_t h, Py_ssize_t w, Py_ssize_t row, Py_ssize_t col, float jump) {
    /* Bitwise, not short-circuit, tests: real surfaces make these outcomes irregular, and a
       mispredicted branch costs more than the few comparisons. Edge pixels read themselves
       (a zero difference) in place of the missing neighbour. */
    const float *pixel = points + 3 * (row * w + col);
    float depth = pixel[2], limit = jump * fabsf(depth);
    Py_ssize_t step_left = col > 0 ? 3 : 0, step_right = col < w - 1 ? 3 : 0;
    Py_ssize_t step_up = row > 0 ? 3 * w : 0, step_down = row < h - 1 ? 3 * w : 0;
    float left = pixel[2 - step_left], right = pixel[2 + step_right];
    float up = pixel[2 - step_up], down = pixel[2 + step_down];
    int horizontal = (left != 0) & (right != 0) & (fabsf(depth - left) > limit) & (fabsf(right - depth) > limit);
    int vertical = (up != 0) & (down != 0) & (fabsf(depth - up) > limit) & (fabsf(down - depth) > limit);
    return horizontal | vertical;
}

typedef struct {
    float r[9]; /* ground <- camera, row-major */
    float half, jump, range_sq_max;
    const float *points;
    const unsigned char *confidence;
    Py_ssize_t h, w;
} Slab;

/* One pixel's tests and output: the row's tail, after its blocks of four. */
static Py_ssize_t slab_pixel(const Slab *s, Py_ssize_t row, Py_ssize_t col, float *out_x, float *out_z, Py_ssize_t n,
                             Py_ssize_t *measured) {
    Py_ssize_t i = row * s->w + col;
    if (!s->confidence[i]) return n;
    const float *q = s->points + 3 * i, *r = s->r;
    float y = r[3] * q[0] + r[4] * q[1] + r[5] * q[2];
    if (!isfinite(y)) return n; /* a NaN or infinite coordinate measured nothing */
    ++*measured;
    if (!(fabsf(y) < s->half)) return n;
    if (s->jump > 0 && is_flying(s->points, s->h, s->w, row, col, s->jump)) return n;
    float range_sq = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
    if (!(range_sq <= s->range_sq_max && range_sq > 0)) return n;
    out_x[n] = r[0] * q[0] + r[1] * q[1] + r[2] * q[2];
    out_z[n] = r[6] * q[0] + r[7] * q[1] + r[8] * q[2];
    return n + 1;
}

/* Four pixels at a time in the compiler's portable vectors (SSE on x86, NEON on ARM), with the
   same float32 operations, lane by lane and in the same order, as `slab_pixel`: the result is bit
   for bit the same. Most blocks hold no slab pixel and cost one test. Blocks stay within a row, so
   the flying-pixel test's left and right neighbours are the block's own depths shifted by one. */
typedef float v4f __attribute__((vector_size(16)));
typedef int v4i __attribute__((vector_size(16)));
typedef unsigned long long v2u64 __attribute__((vector_size(16)));
typedef unsigned char v4u8 __attribute__((vector_size(4)));

static inline v4f v4_abs(v4f v) { return (v4f)((v4i)v & 0x7fffffff); }
static inline v4f v4_splat(float v) { return (v4f){v, v, v, v}; }

/* On x86-64 a second copy for AVX2 (its three-operand encoding spills less), chosen when the module
   loads; AVX2 brings no FMA, so the arithmetic is unchanged. */
#if defined(__x86_64__) && defined(__GNUC__) && defined(__linux__)
#define VECTOR_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define VECTOR_CLONES
#endif

VECTOR_CLONES
static Py_ssize_t slab_row(const Slab *s, Py_ssize_t row, float *restrict out_x, float *restrict out_z,
                           Py_ssize_t n, Py_ssize_t *measured) {
    const Py_ssize_t w = s->w;
    const float *r = s->r;
    const v4f r3 = v4_splat(r[3]), r4 = v4_splat(r[4]), r5 = v4_splat(r[5]);
    const float *above = s->points + 3 * (row > 0 ? row - 1 : row) * w;
    const float *below = s->points + 3 * (row < s->h - 1 ? row + 1 : row) * w;
    const float *line = s->points + 3 * row * w;
    const unsigned char *conf = s->confidence + row * w;
    Py_ssize_t col = 0;
    v4i finite = {0, 0, 0, 0};
    for (; col + 4 <= w; col += 4) {
        const float *q = line + 3 * col;
        v4f a, b, c; /* x0 y0 z0 x1 | y1 z1 x2 y2 | z2 x3 y3 z3 */
        memcpy(&a, q, sizeof a), memcpy(&b, q + 4, sizeof b), memcpy(&c, q + 8, sizeof c);
        v4f x = __builtin_shufflevector(__builtin_shufflevector(a, b, 0, 3, 6, 6), c, 0, 1, 2, 5);
        v4f y = __builtin_shufflevector(__builtin_shufflevector(a, b, 1, 4, 7, 7), c, 0, 1, 2, 6);
        v4f z = __builtin_shufflevector(__builtin_shufflevector(a, b, 2, 5, 5, 5), c, 0, 1, 4, 7);
        v4u8 bytes;
        memcpy(&bytes, conf + col, sizeof bytes);
        v4i confident = __builtin_convertvector(bytes, v4i) != 0;
        v4f ground_y = r3 * x + r4 * y + r5 * z;
        v4i counted = confident & (v4_abs(ground_y) <= FLT_MAX);
        finite -= counted;
        v4i keep = counted & (v4_abs(ground_y) < s->half);
        v2u64 any = (v2u64)keep;
        if (!(any[0] | any[1])) continue;
        v4f range_sq = x * x + y * y + z * z;
        keep &= (range_sq <= s->range_sq_max) & (range_sq > 0);
        if (s->jump > 0) {
            v4f limit = s->jump * v4_abs(z);
            v4f left = {col > 0 ? line[3 * col - 1] : z[0], z[0], z[1], z[2]};
            v4f right = {z[1], z[2], z[3], col + 4 < w ? line[3 * col + 14] : z[3]};
            const float *u = above + 3 * col + 2, *d = below + 3 * col + 2;
            v4f up = {u[0], u[3], u[6], u[9]}, down = {d[0], d[3], d[6], d[9]};
            v4i horizontal = (left != 0) & (right != 0) & (v4_abs(z - left) > limit) & (v4_abs(right - z) > limit);
            v4i vertical = (up != 0) & (down != 0) & (v4_abs(z - up) > limit) & (v4_abs(down - z) > limit);
            keep &= ~(horizontal | vertical);
        }
        v4f ground_x = v4_splat(r[0]) * x + v4_splat(r[1]) * y + v4_splat(r[2]) * z;
        v4f ground_z = v4_splat(r[6]) * x + v4_splat(r[7]) * y + v4_splat(r[8]) * z;
        /* Every lane written, the count advanced by those kept: no branch on an irregular outcome.
           The writes past the count stay inside `out` (n + 3 < H * W: n counts earlier pixels). */
        for (int lane = 0; lane < 4; lane++) {
            out_x[n] = ground_x[lane];
            out_z[n] = ground_z[lane];
            n -= keep[lane];
        }
    }
    *measured += finite[0] + finite[1] + finite[2] + finite[3];
    for (; col < w; col++) n = slab_pixel(s, row, col, out_x, out_z, n, measured);
    return n;
}

static PyObject *slab_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7) {
        PyErr_Format(PyExc_TypeError, "slab_rows takes 7 arguments (points, confidence, rotation, half_width_m, "
                     "max_range_m, flying_pixel_jump, out), got %zd", nargs);
        return NULL;
    }
    double half_width = PyFloat_AsDouble(args[3]), max_range = PyFloat_AsDouble(args[4]);
    double jump = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred()) return NULL;
    Held points = {0}, confidence = {0}, rotation = {0}, out = {0};
    PyObject *result = NULL;
    if (take(args[0], &points, 0, "f", 3, "slab_rows", "points") < 0 || take(args[1], &confidence, 0, "B", 2, "slab_rows", "confidence") < 0
        || take(args[2], &rotation, 0, "f", -1, "slab_rows", "rotation") < 0 || take(args[6], &out, 1, "f", -1, "slab_rows", "out") < 0)
        goto done;
    Py_ssize_t h = points.view.shape[0], w = points.view.shape[1], n_pixels = h * w;
    if (points.view.shape[2] != 3 || confidence.view.shape[0] != h || confidence.view.shape[1] != w) {
        PyErr_Format(PyExc_ValueError, "slab_rows: points must be (H, W, 3) and confidence (H, W), got (%zd, %zd, %zd) "
                     "and (%zd, %zd)", h, w, points.view.shape[2], confidence.view.shape[0], confidence.view.shape[1]);
        goto done;
    }
    if (rotation.view.len != 9 * (Py_ssize_t)sizeof(float)) {
        PyErr_SetString(PyExc_ValueError, "slab_rows: rotation must hold 9 float32 values (3 x 3, row-major)");
        goto done;
    }
    if (out.view.len < 2 * n_pixels * (Py_ssize_t)sizeof(float)) {
        PyErr_Format(PyExc_ValueError, "slab_rows: out must hold 2 * H * W = %zd float32 values, holds %zd",
                     2 * n_pixels, out.view.len / (Py_ssize_t)sizeof(float));
        goto done;
    }
    const float *r = rotation.view.buf;
    /* float32 as numpy compares a float32 array with a Python float; the squared range bound in
       double, as numpy squares the Python float. */
    const Slab slab = {{r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]}, (float)half_width, (float)jump,
                       (float)(max_range * max_range), points.view.buf, confidence.view.buf, h, w};
    float *out_x = out.view.buf;
    Py_ssize_t n = 0, measured = 0;
    for (Py_ssize_t row = 0; row < h; row++) n = slab_row(&slab, row, out_x, out_x + n_pixels, n, &measured);
    result = Py_BuildValue("(nn)", n, measured);
done:
    release(&points);
    release(&confidence);
    release(&rotation);
    release(&out);
    return result;
}

static PyObject *window_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_Format(PyExc_TypeError, "window_rows takes 6 arguments (x, z, window_m, pixel_m, image, points_out), "
                     "got %zd", nargs);
        return NULL;
    }
    double window_m = PyFloat_AsDouble(args[2]), pixel_m = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    if (!(window_m > 0 && pixel_m > 0 && isfinite(window_m) && isfinite(pixel_m))) {
        PyErr_Format(PyExc_ValueError, "window_rows: window_m and pixel_m must be finite and > 0, got %R and %R",
                     args[2], args[3]);
        return NULL;
    }
    Held xs = {0}, zs = {0}, image = {0}, out = {0};
    PyObject *result = NULL;
    if (take(args[0], &xs, 0, "f", -1, "window_rows", "x") < 0 || take(args[1], &zs, 0, "f", -1, "window_rows", "z") < 0
        || take(args[4], &image, 1, "B", -1, "window_rows", "image") < 0 || take(args[5], &out, 1, "f", -1, "window_rows", "points_out") < 0)
        goto done;
    Py_ssize_t n = xs.view.len / (Py_ssize_t)sizeof(float);
    if (zs.view.len != xs.view.len || n == 0) {
        PyErr_Format(PyExc_ValueError, "window_rows: x and z must hold the same number (>= 1) of values, got %zd and %zd",
                     n, zs.view.len / (Py_ssize_t)sizeof(float));
        goto done;
    }
    if (image.view.ndim != 2 || image.view.shape[0] != image.view.shape[1]) {
        PyErr_SetString(PyExc_ValueError, "window_rows: image must be a square 2-D uint8 array");
        goto done;
    }
    if (out.view.len < 2 * n * (Py_ssize_t)sizeof(float)) {
        PyErr_Format(PyExc_ValueError, "window_rows: points_out must hold 2 * N = %zd float32 values", 2 * n);
        goto done;
    }
    const float *x = xs.view.buf, *z = zs.view.buf;
    unsigned char *pixels = image.view.buf;
    float *points = out.view.buf;
    Py_ssize_t size = image.view.shape[0];

    float x_min = x[0];
    for (Py_ssize_t i = 1; i < n; i++) x_min = x[i] < x_min ? x[i] : x_min;
    /* numpy compares a float32 row with a Python float in float32: x < float32(x_min + window_m). */
    float near = (float)((double)x_min + window_m);
    float z_min = INFINITY;
    for (Py_ssize_t i = 0; i < n; i++)
        if (x[i] < near && z[i] < z_min) z_min = z[i];
    float top = (float)((double)z_min + window_m), x0 = (float)(double)x_min, z0 = (float)(double)z_min;
    float pixel = (float)pixel_m, x_far = -INFINITY;
    Py_ssize_t k = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!(x[i] < near && z[i] < top)) continue;
        points[2 * k] = x[i], points[2 * k + 1] = z[i], k++;
        x_far = x[i] > x_far ? x[i] : x_far;
        /* Every window point lies at or beyond the corner, so no index is negative; only the far
           edges can round onto pixel `size`. */
        Py_ssize_t column = (Py_ssize_t)((x[i] - x0) / pixel), row = (Py_ssize_t)((z[i] - z0) / pixel);
        if (column < size && row < size) pixels[row * size + column] = 1;
    }
    result = Py_BuildValue("(nddd)", k, (double)x_min, (double)z_min, (double)x_far);
done:
    release(&xs);
    release(&zs);
    release(&image);
    release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"slab_rows", (PyCFunction)(void (*)(void))slab_rows, METH_FASTCALL,
     "slab_rows(points, confidence, rotation, half_width_m, max_range_m, flying_pixel_jump, out) -> (n, measured)"},
    {"window_rows", (PyCFunction)(void (*)(void))window_rows, METH_FASTCALL,
     "window_rows(x, z, window_m, pixel_m, image, points_out) -> (k, x_min, z_min, x_far)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_stages", "Stages 1-3 compiled (see alignment.slab_columns, projection.window_image).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__stages(void) { return PyModule_Create(&module_def); }
