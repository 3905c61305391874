/* The batch SONQL step (`SONQL._step`) for many small networks on the CPU, fused.

   torch runs the step as ~25 batched operations, each streaming the whole (trials, samples,
   units) activation array through memory, and its tanh costs 3.4 ns an element; here each
   trial's valid samples go through the whole step in blocks of 64 that stay in L1 (8 vectors
   of 8 samples: 8 independent accumulators hide the FMA latency), with a rational tanh.
   Same arithmetic as the torch step: targets r + γ·max_a' Q(s', a') clamped to
   [target_low, target_high], TD error Q(s, a) − y on valid samples only, one step of α on
   ½ Σ td² with every gradient taken at the weights before the step, each error clipped to
   ±error_bound in the gradient (the Huber loss; infinity for none). Layers are the augmented
   matrices of `torch_network.augment` (in + 1 rows, the last one the bias; hidden layers
   carry a constant unit), row-major (trials, in, out).

   Compiled by `native.py` with gcc's vector extensions only (no intrinsics: the same source
   builds for x86-64 and aarch64); no libraries, no allocation; the
   work buffers are thread-local, so threads may step different learners at once. */

#include <stdint.h>
#include <string.h>

#define LANES 8
#define NV 8
#define BLOCK (LANES * NV)
#define MAX_UNITS 64
#define MAX_LAYERS 3

typedef float vf __attribute__((vector_size(4 * LANES)));
typedef int32_t vi __attribute__((vector_size(4 * LANES)));

static inline vf splat(float x) { return (vf){0} + x; }

/* No architecture's intrinsics: a comparison gives −1 (all bits) where true; for numbers this
   is what x86's minps/maxps give, and gcc emits them (or NEON's) where the target has them. */
static inline vf vmin(vf a, vf b) { vi m = a < b; return (vf)(((vi)a & m) | ((vi)b & ~m)); }
static inline vf vmax(vf a, vf b) { vi m = a > b; return (vf)(((vi)a & m) | ((vi)b & ~m)); }

/* tanh as Eigen's rational minimax approximation (degree 13 over 6), within 3e-7. */
static inline vf vtanh(vf x) {
    x = vmax(vmin(x, splat(7.90531110763549805f)), splat(-7.90531110763549805f));
    vf x2 = x * x;
    vf p = x2 * -2.76076847742355e-16f + 2.00018790482477e-13f;
    p = p * x2 + -8.60467152213735e-11f;
    p = p * x2 + 5.12229709037114e-08f;
    p = p * x2 + 1.48572235717979e-05f;
    p = p * x2 + 6.37261928875436e-04f;
    p = p * x2 + 4.89352455891786e-03f;
    vf q = x2 * 1.19825839466702e-06f + 1.18534705686654e-04f;
    q = q * x2 + 2.26843463243900e-03f;
    q = q * x2 + 4.89352518554385e-03f;
    return x * p / q;
}

/* out[o] = Σ_i w[i·in_stride + o·out_stride] · in[i], for NV vectors of samples; a hidden
   layer applies tanh and sets its last unit, the constant one, to exactly 1. */
static void dense(const float *w, int n_in, int n_out, int in_stride, int out_stride,
                  vf in[][NV], vf out[][NV], int hidden) {
    int n_computed = hidden ? n_out - 1 : n_out;
    for (int o = 0; o < n_computed; o++) {
        vf acc[NV] = {{0}};
        for (int i = 0; i < n_in; i++) {
            vf wv = splat(w[i * in_stride + o * out_stride]);
            for (int v = 0; v < NV; v++) acc[v] += wv * in[i][v];
        }
        for (int v = 0; v < NV; v++) out[o][v] = hidden ? vtanh(acc[v]) : acc[v];
    }
    if (hidden)
        for (int v = 0; v < NV; v++) out[n_out - 1][v] = splat(1.0f);
}

/* The whole network: act[0] holds the input, act[l] layer l's input; Q ends in act[n_layers][0]. */
static void forward(float *const *weights, const int *sizes, int n_layers, int64_t trial,
                    vf act[][MAX_UNITS][NV]) {
    for (int l = 0; l < n_layers; l++) {
        int n_in = sizes[l], n_out = sizes[l + 1];
        const float *w = weights[l] + trial * n_in * n_out;
        dense(w, n_in, n_out, n_out, 1, act[l], act[l + 1], l < n_layers - 1);
    }
}

/* Gather a block of samples (their indices in `rows`, `count` of them, the rest zero) from
   row-major (samples, width) into unit-major vectors. */
static void gather(const float *rows_base, int width, const int *rows, int count,
                   vf out[][NV]) {
    float *flat = (float *)out;
    memset(flat, 0, sizeof(float) * BLOCK * width);
    for (int k = 0; k < count; k++) {
        const float *row = rows_base + (int64_t)rows[k] * width;
        for (int i = 0; i < width; i++) flat[i * BLOCK + k] = row[i];
    }
}

int sonql_batch_step(int n_nets, int n_samples, int n_layers, const int *sizes,
                     float *const *weights, const float *inputs, const float *next_inputs,
                     const float *reward, const float *discount, const uint8_t *valid,
                     const float *scaled_actions, int n_actions, float target_low,
                     float target_high, float learning_rate, float error_bound,
                     float *td_out) {
    if (n_layers < 1 || n_layers > MAX_LAYERS) return 1;
    for (int l = 0; l <= n_layers; l++)
        if (sizes[l] < 1 || sizes[l] > MAX_UNITS) return 2;
    if (sizes[n_layers] != 1 || sizes[0] < 2) return 3;
    const int in_width = sizes[0], state_width = in_width - 2; /* [s, a, 1] */

    static _Thread_local vf act[MAX_LAYERS + 1][MAX_UNITS][NV];
    static _Thread_local vf delta[2][MAX_UNITS][NV];
    static _Thread_local vf grad[MAX_LAYERS][MAX_UNITS * MAX_UNITS];
    vf target[NV];
    int rows[BLOCK];

    for (int64_t t = 0; t < n_nets; t++) {
        for (int l = 0; l < n_layers; l++)
            memset(grad[l], 0, sizeof(vf) * sizes[l] * sizes[l + 1]);
        const int64_t base = t * n_samples;
        int next_row = 0;
        while (next_row < n_samples) {
            int count = 0;
            while (count < BLOCK && next_row < n_samples) {
                if (valid[base + next_row]) rows[count++] = next_row;
                next_row++;
            }
            if (count == 0) break;

            /* targets: the best next Q over the discretised actions */
            gather(next_inputs + base * (state_width + 1), state_width + 1, rows, count, act[0]);
            for (int v = 0; v < NV; v++) act[0][state_width + 1][v] = act[0][state_width][v];
            vf best[NV];
            for (int a = 0; a < n_actions; a++) {
                for (int v = 0; v < NV; v++) act[0][state_width][v] = splat(scaled_actions[a]);
                forward(weights, sizes, n_layers, t, act);
                for (int v = 0; v < NV; v++)
                    best[v] = a == 0 ? act[n_layers][0][v] : vmax(best[v], act[n_layers][0][v]);
            }
            float *target_block = (float *)target;
            for (int k = 0; k < count; k++) {
                int64_t s = base + rows[k];
                /* the product rounded before the add (volatile: no FMA), as the one-step
                   target γ·best·live + r always was: earlier runs stay bit for bit */
                volatile float discounted = ((float *)best)[k] * discount[s];
                float y = discounted + reward[s];
                target_block[k] = y < target_low ? target_low : y > target_high ? target_high : y;
            }
            for (int k = count; k < BLOCK; k++) target_block[k] = 0.0f;

            /* forward at (s, a), TD errors, back-propagation into the gradient sums */
            gather(inputs + base * in_width, in_width, rows, count, act[0]);
            forward(weights, sizes, n_layers, t, act);
            float *td_block = (float *)delta[0][0];
            for (int v = 0; v < NV; v++) delta[0][0][v] = act[n_layers][0][v] - target[v];
            for (int k = 0; k < count; k++) td_out[base + rows[k]] = td_block[k];
            for (int k = count; k < BLOCK; k++) td_block[k] = 0.0f; /* padding learns nothing */
            for (int k = 0; k < count; k++) { /* the Huber loss's gradient; inf: none */
                float e = td_block[k];
                td_block[k] = e > error_bound ? error_bound : e < -error_bound ? -error_bound : e;
            }

            int cur = 0;
            for (int l = n_layers - 1; l >= 0; l--) {
                int n_in = sizes[l], n_out = sizes[l + 1];
                vf(*h)[NV] = act[l];
                vf(*d)[NV] = delta[cur];
                vf *g = grad[l];
                for (int i = 0; i < n_in; i++)
                    for (int o = 0; o < n_out; o++) {
                        vf sum = g[i * n_out + o];
                        for (int v = 0; v < NV; v++) sum += h[i][v] * d[o][v];
                        g[i * n_out + o] = sum;
                    }
                if (l > 0) {
                    const float *w = weights[l] + t * n_in * n_out;
                    dense(w, n_out, n_in, 1, n_out, d, delta[1 - cur], 0);
                    cur = 1 - cur;
                    for (int i = 0; i < n_in; i++)
                        for (int v = 0; v < NV; v++)
                            delta[cur][i][v] *= 1.0f - h[i][v] * h[i][v];
                }
            }
        }
        for (int l = 0; l < n_layers; l++) {
            int n = sizes[l] * sizes[l + 1];
            float *w = weights[l] + t * n;
            for (int j = 0; j < n; j++) {
                vf g = grad[l][j];
                float sum = 0.0f;
                for (int k = 0; k < LANES; k++) sum += g[k];
                w[j] -= learning_rate * sum;
            }
        }
    }
    return 0;
}
