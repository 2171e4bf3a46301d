/* The paper's CNN in fp32, computed only where the image has something (issue 13: CNN <= 0.15 ms).

The input is a binary side view: a few hundred of its 10 000 pixels are set, and each layer's
output differs from the output for an empty image only near them (median 143 of 2 500 positions
after the first pooling, 50 of 625 after the second, on the walks). Every layer before the
softmax is affine between its ReLUs and poolings, so each is computed as the empty image's map,
precomputed once, plus the contributions of the positions whose input differs from the empty
image's: about 1.6 M multiply-adds of the dense network's 25 M. The arithmetic is float32 in a
different order from onnxruntime's, so probabilities agree to ~1e-6, not to the bit.

Layouts, channels last, float32: w1 [9 taps][16]; w2 [9][16][32]; w3 [9][32][64] (tap = 3 dy +
dx, the ONNX kernel's row and column); fc [625 positions][5][64]. The empty image's maps: e1 [16]
(after pooling 1: the same everywhere), p2 [2500][32] (conv 2 before its ReLU), e2 [625][32]
(after pooling 2), p3 [625][64] (conv 3 before its ReLU), logits0 [5].

network(w1, b1, e1, w2, p2, e2, w3, p3, fc, logits0[, quantized]) -> capsule   (the arrays are copied)
classify(capsule, image, out): image (100, 100) uint8, C-contiguous; out: 5 float32 probabilities.

With `quantized` (float64: s1, m2[32], m3[64], fc_scale[5], fc_bias[5], acc0[5]) it computes the
int8 model (efrs_cnn_int8.onnx) as onnxruntime computes it on x86-64 with AVX2: conv 1 in float32;
its pooled output quantized to uint8 (round(v / s1), zero point 0); convs 2 and 3 as integer sums
of uint8 activations times int8 weights plus the int32 bias, requantized to uint8 as
round(float(acc) * m[c]); the fully connected layer's integer sum scaled by fc_scale plus
fc_bias. Then the arrays hold integers: w2, w3, fc the int8 weights (fc's in the int8 model's
channels-last order), p2, p3 the empty image's integer sums, e1, e2 its uint8 activations;
logits0 is unused (acc0 holds the empty image's fully connected sums). Every sum stays below 2^24,
so float32 adds them exactly in any order (sparse_cnn.py checks the bound from the weights); the
fully connected sum is carried in double every 32 positions for the same reason.

onnxruntime's u8s8 kernels on AVX2 (vpmaddubsw) add the products of each pair of adjacent input
channels in int16 with saturation before widening; measured: with that rule, numpy reproduces its
every requantized value on the recordings, without it ~1 in 10^5 differs, by up to 12. So the
engine adds, where a pair's products can pass 32767, the saturated pair minus the plain one
(`saturate_pairs`): the figures in models/evaluation are those of that arithmetic, and the
engine gives them on every CPU, where onnxruntime's own int8 output depends on the CPU's kernels.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define S1 100
#define S2 50
#define S3 25
#define C1 16
#define C2 32
#define C3 64
#define K 5
#define CAPSULE "efrs_service.perception._sparse_cnn.Network"
#define N_QUANTIZED (1 + C2 + C3 + 3 * K)
#define INT16_MAX_ 32767
#define FC_FLUSH 32 /* positions summed in float32 before the double: 32 x 8 x 255 x 127 < 2^24 */

enum { W1, B1, E1, W2, P2, E2, W3, P3, FC, LOGITS0, N_ARRAYS };
static const Py_ssize_t SIZES[N_ARRAYS] = {9 * C1, C1, C1, 9 * C1 * C2, S2 * S2 * C2, S3 * S3 * C2,
                                           9 * C2 * C3, S3 * S3 * C3, S3 * S3 * C3 * K, K};
static const char *NAMES[N_ARRAYS] = {"w1", "b1", "e1", "w2", "p2", "e2", "w3", "p3", "fc", "logits0"};

typedef struct {
    float *a[N_ARRAYS];
    /* Scratch, reused call after call: pre-activations where touched, and a stamp per position
       saying in which call it was first touched (so nothing is cleared between calls). */
    float y1[S1 * S1][C1], y2[S2 * S2][C2], y3[S3 * S3][C3];
    unsigned stamp1[S1 * S1], stamp2[S2 * S2], stamp3[S3 * S3], pool1[S2 * S2], pool2[S3 * S3];
    int touched1[S1 * S1], touched2[S2 * S2], touched3[S3 * S3], blocks1[S2 * S2], blocks2[S3 * S3];
    float delta1[S2 * S2][C1], delta2[S3 * S3][C2];
    int active1[S2 * S2], active2[S3 * S3];
    unsigned call;
    int quantized;
    float s1, m2[C2], m3[C3];
    float pair_max2[C1], pair_max3[C2]; /* each input channel's largest |weight| over taps and outputs */
    double fc_scale[K], fc_bias[K], acc0[K];
    float q3e[S3 * S3][C3]; /* the empty image's uint8 activations after conv 3 */
} Network;

/* uint8 requantization as onnxruntime's: round half to even, saturated to 0..255 (the zero point is
   0, so the low end is the ReLU). */
static inline float to_uint8(float v) {
    /* Clamped first (the same for integer bounds), then rounded by adding and taking away 2^23,
       where float32's spacing is 1: rintf is a library call on x86-64's baseline. */
    float clamped = v < 0.0f ? 0.0f : v > 255.0f ? 255.0f : v;
    return (clamped + 8388608.0f) - 8388608.0f;
}

static void free_network(PyObject *capsule) {
    Network *net = PyCapsule_GetPointer(capsule, CAPSULE);
    if (!net) return;
    for (int i = 0; i < N_ARRAYS; i++) PyMem_Free(net->a[i]);
    PyMem_Free(net);
}

/* 2x2 max pooling of ReLU(y) over the blocks holding a touched position, against the empty
   image's pooled map `empty` (block b's at empty + b * empty_stride); an untouched position holds
   the empty image's pre-activation `base` (with `base_stride`, as for `scatter`). Writes the
   blocks whose value differs as (index, delta). `size` is even. */
static int pool_deltas(int size, int c, const float *y, const unsigned *stamp, unsigned call, const float *base,
                       int base_stride, const int *touched, int n_touched, unsigned *pooled, int *blocks,
                       const float *empty, int empty_stride, float *delta, int *active, float divisor,
                       const float *multipliers) {
    int n_blocks = 0, n_active = 0, half = size / 2;
    for (int t = 0; t < n_touched; t++) {
        int p = touched[t], b = (p / size / 2) * half + (p % size) / 2;
        if (pooled[b] == call) continue;
        pooled[b] = call;
        blocks[n_blocks++] = b;
    }
    for (int k = 0; k < n_blocks; k++) {
        int b = blocks[k], top = (b / half) * 2, left = (b % half) * 2;
        float value[C2];
        for (int ch = 0; ch < c; ch++) value[ch] = 0.0f; /* ReLU's floor */
        for (int q = 0; q < 4; q++) {
            int p = (top + q / 2) * size + left + q % 2;
            const float *v = stamp[p] == call ? y + (Py_ssize_t)p * c : base + (Py_ssize_t)p * base_stride;
            for (int ch = 0; ch < c; ch++) value[ch] = v[ch] > value[ch] ? v[ch] : value[ch];
        }
        /* int8: uint8 activations, quantized after the pooling (conv 1: the pooled float, as
           QuantizeLinear divides) or requantized (an integer sum times its channel's multiplier;
           rounding is monotonic, so the maximum of the quantized values is this). */
        if (divisor != 0.0f)
            for (int ch = 0; ch < c; ch++) value[ch] = to_uint8(value[ch] / divisor);
        else if (multipliers)
            for (int ch = 0; ch < c; ch++) value[ch] = to_uint8(value[ch] * multipliers[ch]);
        const float *e = empty + (Py_ssize_t)b * empty_stride;
        float *d = delta + (Py_ssize_t)n_active * c;
        int differs = 0;
        for (int ch = 0; ch < c; ch++) d[ch] = value[ch] - e[ch], differs |= d[ch] != 0.0f;
        if (differs) active[n_active++] = b;
    }
    return n_active;
}

/* The int16 saturation of onnxruntime's u8s8 pair sums (see the top): input position (row, col)
   changed from the activations `old` to `now` (c_in each); for every output position it reaches
   and every input channel pair whose products can pass int16, add to y (already initialised by
   scatter) sat(w_a a + w_b b) - (w_a a + w_b b) for the new values minus the same for the old. A
   pair's bound uses its channels' largest weights, so most pairs are passed over at once. */
static void saturate_pairs(int row, int col, int size, const float *now, const float *old, int c_in, int c_out,
                           const float *weights, const float *pair_max, float *y) {
    for (int c = 0; c < c_in; c += 2) {
        float reach_now = pair_max[c] * now[c] + pair_max[c + 1] * now[c + 1];
        float reach_old = pair_max[c] * old[c] + pair_max[c + 1] * old[c + 1];
        if (reach_now <= INT16_MAX_ && reach_old <= INT16_MAX_) continue;
        for (int dy = 0; dy < 3; dy++) {
            int out_row = row - (dy - 1);
            if (out_row < 0 || out_row >= size) continue;
            for (int dx = 0; dx < 3; dx++) {
                int out_col = col - (dx - 1);
                if (out_col < 0 || out_col >= size) continue;
                const float *wa = weights + ((Py_ssize_t)(3 * dy + dx) * c_in + c) * c_out, *wb = wa + c_out;
                float *target = y + (Py_ssize_t)(out_row * size + out_col) * c_out;
                for (int o = 0; o < c_out; o++) {
                    float correction = 0.0f;
                    for (int version = 0; version < 2; version++) {
                        const float *x = version ? old : now;
                        float sum = wa[o] * x[c] + wb[o] * x[c + 1]; /* integers, exact */
                        float saturated = sum > INT16_MAX_ ? INT16_MAX_ : sum < -INT16_MAX_ - 1 ? -INT16_MAX_ - 1 : sum;
                        correction += version ? sum - saturated : saturated - sum;
                    }
                    target[o] += correction;
                }
            }
        }
    }
}

#define LANES 4
#define TARGET
#define SUFFIX generic
#include "_sparse_cnn_layers.h"

/* On x86-64 an AVX2 copy too, chosen when the module loads if the CPU has AVX2 (no FMA: the sums
   are the same operations). */
#if defined(__x86_64__) && defined(__GNUC__)
#define LANES 8
#define TARGET __attribute__((target("avx2")))
#define SUFFIX avx2
#include "_sparse_cnn_layers.h"
#endif

static void (*run)(Network *, const unsigned char *, float *) = run_generic;


static int float_buffer(PyObject *object, Py_buffer *view, Py_ssize_t count, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (!PyObject_CheckBuffer(object) || PyObject_GetBuffer(object, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "_sparse_cnn: %s must be a C-contiguous%s float32 array", name,
                     writable ? " writable" : "");
        return -1;
    }
    const char *format = view->format ? view->format : "B";
    if (*format == '<' || *format == '=' || *format == '@') format++;
    if (strcmp(format, "f") != 0 || view->len != count * (Py_ssize_t)sizeof(float)) {
        PyErr_Format(PyExc_ValueError, "_sparse_cnn: %s must hold %zd float32 values, got %zd bytes of format '%s'",
                     name, count, view->len, view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static int quantized_parameters(Network *net, PyObject *object) {
    Py_buffer view;
    if (!PyObject_CheckBuffer(object) || PyObject_GetBuffer(object, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_TypeError, "_sparse_cnn: quantized must be a C-contiguous float64 array");
        return -1;
    }
    const char *format = view.format ? view.format : "B";
    if (*format == '<' || *format == '=' || *format == '@') format++;
    if (strcmp(format, "d") != 0 || view.len != N_QUANTIZED * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "_sparse_cnn: quantized must hold %d float64 values, got %zd bytes of format '%s'",
                     N_QUANTIZED, view.len, view.format ? view.format : "B");
        PyBuffer_Release(&view);
        return -1;
    }
    const double *q = view.buf;
    net->quantized = 1, net->s1 = (float)q[0];
    for (int c = 0; c < C2; c++) net->m2[c] = (float)q[1 + c];
    for (int c = 0; c < C3; c++) net->m3[c] = (float)q[1 + C2 + c];
    for (int k = 0; k < K; k++) {
        net->fc_scale[k] = q[1 + C2 + C3 + k], net->fc_bias[k] = q[1 + C2 + C3 + K + k];
        net->acc0[k] = q[1 + C2 + C3 + 2 * K + k];
    }
    PyBuffer_Release(&view);
    for (int c = 0; c < C1; c++) { /* the largest |w| of each input channel over taps and outputs */
        float most = 0.0f;
        for (int t = 0; t < 9; t++)
            for (int o = 0; o < C2; o++) most = fmaxf(most, fabsf(net->a[W2][(t * C1 + c) * C2 + o]));
        net->pair_max2[c] = most;
    }
    for (int c = 0; c < C2; c++) {
        float most = 0.0f;
        for (int t = 0; t < 9; t++)
            for (int o = 0; o < C3; o++) most = fmaxf(most, fabsf(net->a[W3][(t * C2 + c) * C3 + o]));
        net->pair_max3[c] = most;
    }
    for (int p = 0; p < S3 * S3; p++)
        for (int c = 0; c < C3; c++) net->q3e[p][c] = to_uint8(net->a[P3][p * C3 + c] * net->m3[c]);
    if (!(net->s1 > 0.0f)) {
        PyErr_SetString(PyExc_ValueError, "_sparse_cnn: the int8 model's first activation scale must be positive");
        return -1;
    }
    return 0;
}

static PyObject *network(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != N_ARRAYS && nargs != N_ARRAYS + 1) {
        PyErr_Format(PyExc_TypeError, "network takes %d arrays (w1, b1, e1, w2, p2, e2, w3, p3, fc, logits0) and, for "
                     "the int8 model, a float64 array of its scales; got %zd", N_ARRAYS, nargs);
        return NULL;
    }
    Network *net = PyMem_Calloc(1, sizeof(Network));
    if (!net) return PyErr_NoMemory();
    for (int i = 0; i < N_ARRAYS; i++) {
        Py_buffer view;
        if (float_buffer(args[i], &view, SIZES[i], 0, NAMES[i]) < 0) goto fail;
        net->a[i] = PyMem_Malloc((size_t)view.len);
        if (net->a[i]) memcpy(net->a[i], view.buf, (size_t)view.len);
        PyBuffer_Release(&view);
        if (!net->a[i]) {
            PyErr_NoMemory();
            goto fail;
        }
    }
    if (nargs == N_ARRAYS + 1 && quantized_parameters(net, args[N_ARRAYS]) < 0) goto fail;
    PyObject *capsule = PyCapsule_New(net, CAPSULE, free_network);
    if (capsule) return capsule;
fail:
    for (int i = 0; i < N_ARRAYS; i++) PyMem_Free(net->a[i]);
    PyMem_Free(net);
    return NULL;
}

static PyObject *classify(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "classify takes 3 arguments (network, image, out), got %zd", nargs);
        return NULL;
    }
    if (!PyCapsule_IsValid(args[0], CAPSULE)) {
        PyErr_Format(PyExc_TypeError, "classify: network must be what network() returned, got %.100s",
                     Py_TYPE(args[0])->tp_name);
        return NULL;
    }
    Network *net = PyCapsule_GetPointer(args[0], CAPSULE);
    Py_buffer image, out;
    if (!PyObject_CheckBuffer(args[1]) || PyObject_GetBuffer(args[1], &image, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_TypeError, "classify: image must be a C-contiguous (100, 100) uint8 array");
        return NULL;
    }
    const char *format = image.format ? image.format : "B";
    if (strcmp(format, "B") != 0 || image.ndim != 2 || image.shape[0] != S1 || image.shape[1] != S1) {
        PyErr_Format(PyExc_ValueError, "classify: image must be a (100, 100) uint8 array, got %d-D format '%s'",
                     image.ndim, format);
        PyBuffer_Release(&image);
        return NULL;
    }
    if (float_buffer(args[2], &out, K, 1, "out") < 0) {
        PyBuffer_Release(&image);
        return NULL;
    }
    run(net, image.buf, out.buf);
    PyBuffer_Release(&image);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"network", (PyCFunction)(void (*)(void))network, METH_FASTCALL,
     "network(w1, b1, e1, w2, p2, e2, w3, p3, fc, logits0) -> capsule"},
    {"classify", (PyCFunction)(void (*)(void))classify, METH_FASTCALL, "classify(network, image, out) -> None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "_sparse_cnn", "The paper's CNN where the image has something (see sparse_cnn.py).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__sparse_cnn(void) {
#if defined(__x86_64__) && defined(__GNUC__)
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2")) run = run_avx2;
#endif
    return PyModule_Create(&module_def);
}
