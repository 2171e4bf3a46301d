/* What the profile kernels (_edges.c, _shape.c) share: reading a 1-D float row of any stride, and
   the running median of a profile. Static functions, one copy per extension. */
#ifndef EFRS_PROFILE_H
#define EFRS_PROFILE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

typedef struct {
    const char *data;
    Py_ssize_t stride;
    int is_float;
} Row;

static inline double row_at(const Row *row, Py_ssize_t i) {
    const char *item = row->data + i * row->stride;
    return row->is_float ? (double)*(const float *)item : *(const double *)item;
}

static int get_row(PyObject *object, Py_buffer *view, Row *row, const char *function, const char *name) {
    if (!PyObject_CheckBuffer(object)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a 1-D float32 or float64 array, got %.100s", function, name,
                     Py_TYPE(object)->tp_name);
        return -1;
    }
    if (PyObject_GetBuffer(object, view, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return -1;
    const char *format = view->format ? view->format : "B";
    if (*format == '<' || *format == '=' || *format == '@') format++;
    int is_float = strcmp(format, "f") == 0, is_double = strcmp(format, "d") == 0;
    if (view->ndim != 1 || !(is_float || is_double)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be a 1-D float32 or float64 array, got %d-D format '%s'",
                     function, name, view->ndim, view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    *row = (Row){(const char *)view->buf, view->strides[0], is_float};
    return 0;
}

/* reference_shape.running_median5's min/max network, the ends repeated: the median of each value
   and its two neighbours either side. */
static inline void running_median5(const double *values, Py_ssize_t n, double *out) {
    if (n < 5) {
        memcpy(out, values, (size_t)n * sizeof(double));
        return;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_ssize_t ia = i - 2 < 0 ? 0 : i - 2, ib = i - 1 < 0 ? 0 : i - 1;
        Py_ssize_t ic = i + 1 > n - 1 ? n - 1 : i + 1, id = i + 2 > n - 1 ? n - 1 : i + 2;
        double a = values[ia], b = values[ib], c = values[ic], d = values[id], e = values[i];
        double low = fmax(fmin(a, b), fmin(c, d)), high = fmin(fmax(a, b), fmax(c, d));
        out[i] = fmax(fmin(low, high), fmin(fmax(low, high), e));
    }
}

#endif
