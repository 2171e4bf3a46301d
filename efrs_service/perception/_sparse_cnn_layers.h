/* The layers of _sparse_cnn.c for one vector width, included once per width: LANES floats per
   vector (4: the 16-byte vectors of SSE2 and NEON; 8: AVX2's), TARGET the instruction set the
   functions are compiled for, SUFFIX their names' ending. Wider vectors than the target has would
   be split piecewise by the compiler, so each width has its own copy. */
#define CAT_(a, b) a##_##b
#define CAT(a, b) CAT_(a, b)
#define NAME(name) CAT(name, SUFFIX)
#define VF CAT(vf, SUFFIX)
#define VI CAT(vi, SUFFIX)
typedef float VF __attribute__((vector_size(4 * LANES)));
typedef int VI __attribute__((vector_size(4 * LANES)));

/* y[o] += sum over c of delta[c] w[c][o], for o < c_out (8, 16, 32 or 64): every layer's inner
   loop. All of y's eight-channel blocks stay in registers across the input channels, so the
   multiply-adds of one channel are independent of each other's (one accumulator would chain
   them at an add's latency each). Inlined with a constant c_out, so the blocks are unrolled. */

TARGET static inline void NAME(add_tap)(float *restrict y, const float *restrict w, const float *restrict delta,
                           const int *restrict channels, int n_channels, int c_out) {
    /* 8 LANES outputs at a time: eight accumulators, half of SSE's or NEON's registers */
    for (int o = 0; o < c_out; o += 8 * LANES) {
        VF acc[8];
        int blocks = c_out - o < 8 * LANES ? (c_out - o) / LANES : 8;
        for (int k = 0; k < blocks; k++) memcpy(&acc[k], y + o + LANES * k, sizeof acc[k]);
        for (int j = 0; j < n_channels; j++) {
            int c = channels[j];
            const float *row = w + (Py_ssize_t)c * c_out + o;
            for (int k = 0; k < blocks; k++) {
                VF weights;
                memcpy(&weights, row + LANES * k, sizeof weights);
                acc[k] += delta[c] * weights;
            }
        }
        for (int k = 0; k < blocks; k++) memcpy(y + o + LANES * k, &acc[k], sizeof acc[k]);
    }
}

/* Adds input position (row, col)'s `delta` (c_in values) through a 3x3 "same" convolution to
   every output position it reaches, initialising a position from the empty image's map `base`
   (position p's at base + p * base_stride) when first touched. */
TARGET static inline void NAME(scatter)(int row, int col, int size, const float *delta, int c_in, int c_out, const float *weights,
                           const float *base, int base_stride, float *y, unsigned *stamp, int *touched, int *n_touched,
                           unsigned call) {
    /* Only the channels that changed: after a ReLU, many are zero in both images. */
    int channels[C2], n_channels = 0;
    for (int c = 0; c < c_in; c++)
        if (delta[c] != 0.0f) channels[n_channels++] = c;
    for (int dy = 0; dy < 3; dy++) {
        int out_row = row - (dy - 1);
        if (out_row < 0 || out_row >= size) continue;
        for (int dx = 0; dx < 3; dx++) {
            int out_col = col - (dx - 1);
            if (out_col < 0 || out_col >= size) continue;
            int p = out_row * size + out_col;
            float *target = y + (Py_ssize_t)p * c_out;
            if (stamp[p] != call) {
                stamp[p] = call;
                memcpy(target, base + (Py_ssize_t)p * base_stride, sizeof(float) * (size_t)c_out);
                touched[(*n_touched)++] = p;
            }
            NAME(add_tap)(target, weights + (Py_ssize_t)(3 * dy + dx) * c_in * c_out, delta, channels, n_channels, c_out);
        }
    }
}

TARGET static void NAME(run)(Network *net, const unsigned char *image, float *out) {
    unsigned call = ++net->call;
    if (call == 0) { /* the stamps wrapped round: start them afresh */
        memset(net->stamp1, 0, sizeof net->stamp1), memset(net->stamp2, 0, sizeof net->stamp2);
        memset(net->stamp3, 0, sizeof net->stamp3), memset(net->pool1, 0, sizeof net->pool1);
        memset(net->pool2, 0, sizeof net->pool2);
        call = net->call = 1;
    }
    float *const *a = net->a;
    int n1 = 0, n2 = 0, n3 = 0;
    /* Conv 1: its empty map is its bias; every set pixel adds its value through the 3x3 kernel. */
    for (int p = 0; p < S1 * S1; p++) {
        if (!image[p]) continue;
        float value = (float)image[p];
        NAME(scatter)(p / S1, p % S1, S1, &value, 1, C1, a[W1], a[B1], 0, &net->y1[0][0], net->stamp1, net->touched1, &n1,
                call);
    }
    int q = net->quantized;
    int m1 = pool_deltas(S1, C1, &net->y1[0][0], net->stamp1, call, a[B1], 0, net->touched1, n1, net->pool1,
                         net->blocks1, a[E1], 0, &net->delta1[0][0], net->active1, q ? net->s1 : 0.0f, NULL);
    for (int k = 0; k < m1; k++) {
        int b = net->active1[k];
        NAME(scatter)(b / S2, b % S2, S2, net->delta1[k], C1, C2, a[W2], a[P2], C2, &net->y2[0][0], net->stamp2,
                net->touched2, &n2, call);
        if (q) {
            float now[C1];
            for (int c = 0; c < C1; c++) now[c] = a[E1][c] + net->delta1[k][c];
            saturate_pairs(b / S2, b % S2, S2, now, a[E1], C1, C2, a[W2], net->pair_max2, &net->y2[0][0]);
        }
    }
    int m2 = pool_deltas(S2, C2, &net->y2[0][0], net->stamp2, call, a[P2], C2, net->touched2, n2, net->pool2,
                         net->blocks2, a[E2], C2, &net->delta2[0][0], net->active2, 0.0f, q ? net->m2 : NULL);
    for (int k = 0; k < m2; k++) {
        int b = net->active2[k];
        NAME(scatter)(b / S3, b % S3, S3, net->delta2[k], C2, C3, a[W3], a[P3], C3, &net->y3[0][0], net->stamp3,
                net->touched3, &n3, call);
        if (q) {
            const float *old = a[E2] + (Py_ssize_t)b * C2;
            float now[C2];
            for (int c = 0; c < C2; c++) now[c] = old[c] + net->delta2[k][c];
            saturate_pairs(b / S3, b % S3, S3, now, old, C2, C3, a[W3], net->pair_max3, &net->y3[0][0]);
        }
    }
    /* The fully connected layer: the empty image's logits plus each touched position's change,
       eight channels at a time into one accumulator per class. */
    VF acc[K] = {{0}};
    double carried[K] = {0}; /* int8: the exact integer sums, FC_FLUSH positions at a time */
    for (int t = 0; t < n3; t++) {
        int p = net->touched3[t];
        const float *y = net->y3[p], *base = a[P3] + (Py_ssize_t)p * C3, *w = a[FC] + (Py_ssize_t)p * K * C3;
        for (int o = 0; o < C3; o += LANES) {
            VF now, empty, zero = {0};
            memcpy(&now, y + o, sizeof now), memcpy(&empty, base + o, sizeof empty);
            if (q) { /* to_uint8 in vectors: clamped to 0..255 first, then rounded half to even by 2^23 */
                VF m, top = zero + 255.0f, magic = zero + 8388608.0f;
                memcpy(&m, net->m3 + o, sizeof m), memcpy(&empty, net->q3e[p] + o, sizeof empty);
                now *= m;
                now = (VF)((VI)now & ~(now < zero));
                VI high = now > top;
                now = (VF)(((VI)now & ~high) | ((VI)top & high));
                now = (now + magic) - magic;
            } else {
                now = (VF)((VI)now & (now > zero)); /* ReLU, by the comparison's mask */
                empty = (VF)((VI)empty & (empty > zero));
            }
            VF d = now - empty;
            for (int k = 0; k < K; k++) {
                VF weights;
                memcpy(&weights, w + k * C3 + o, sizeof weights);
                acc[k] += d * weights;
            }
        }
        if (q && (t % FC_FLUSH == FC_FLUSH - 1 || t == n3 - 1)) {
            for (int k = 0; k < K; k++) {
                for (int lane = 0; lane < LANES; lane++) carried[k] += acc[k][lane];
                acc[k] = (VF){0};
            }
        }
    }
    double logits[K];
    for (int k = 0; k < K; k++) {
        if (q) {
            logits[k] = (net->acc0[k] + carried[k]) * net->fc_scale[k] + net->fc_bias[k];
            continue;
        }
        float sum = a[LOGITS0][k];
        for (int lane = 0; lane < LANES; lane++) sum += acc[k][lane];
        logits[k] = sum;
    }
    double top = -INFINITY, total = 0.0;
    for (int k = 0; k < K; k++) top = logits[k] > top ? logits[k] : top;
    for (int k = 0; k < K; k++) logits[k] = exp(logits[k] - top), total += logits[k];
    for (int k = 0; k < K; k++) out[k] = (float)(logits[k] / total);
}

#undef VF
#undef VI
#undef NAME
#undef LANES
#undef TARGET
#undef SUFFIX
