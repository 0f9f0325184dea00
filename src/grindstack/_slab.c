/* grindstack._slab: the volume slab's per-slice passes in fused loops (issue #31).
 *
 * Each function computes, bit for bit, what the numpy path of grindstack.imaging computes
 * (the same IEEE float32 operations in the same order per pixel; tests/test_volume_kernels.py
 * compares both), in one pass over the slice instead of several full-size numpy passes with
 * their temporaries:
 *
 *   equalise(src, out, coeffs, table)   imaging.equalise_bilinear_noise of the fractions
 *       imaging.bilinear_fractions gives, rounded and clipped back to the slice's dtype; the
 *       fractions are computed per pixel as there (a float32 column term plus a float32 row
 *       term, minus its floor), the x pass, then the y pass on three rows held at a time.
 *   block_means(src, k, pad, out)       the mean of each k x k block of integer samples:
 *       integer sums (exact, as the float sums of numpy are for these sizes), divided in
 *       double and rounded to float32 (what numpy's mean of float32 or float64 sums gives);
 *       pad: the last partial blocks padded symmetrically (np.pad mode "symmetric"), else
 *       dropped.
 *   linear_up2(small, out, iy0, iy1, wy, wy1, ix0, ix1, wx, wx1)   imaging._linear_up along
 *       y then x: lo * (1 - w) + hi * w per axis, float32.
 *   subtract_level(src, blur, level, out)   flatten_background's subtract mode:
 *       rint((v - blur) + level), clipped to the dtype.
 *
 * Sources and outputs are C-contiguous; src uint8 or uint16. floor and rint are computed
 * exactly without libm calls (floor_exact, rint_clip), so the row loops vectorise. Build with
 * -ffp-contract=off (no fused multiply-add), without -ffast-math and with -fno-trapping-math
 * (no value changes; the selects of those loops may then be vectorised), as setup.py does.
 * The GIL is released around the loops.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* 0 uint8, 1 uint16, 2 float32, 3 intp (int64), -1 otherwise */
static int
kind_of(const Py_buffer *b) {
    const char *f = b->format ? b->format : "B";
    if (*f == '@' || *f == '=') {
        f++;
    }
    if (!strcmp(f, "B") && b->itemsize == 1) {
        return 0;
    }
    if (!strcmp(f, "H") && b->itemsize == 2) {
        return 1;
    }
    if (!strcmp(f, "f") && b->itemsize == 4) {
        return 2;
    }
    if ((!strcmp(f, "l") || !strcmp(f, "q")) && b->itemsize == 8) {
        return 3;
    }
    return -1;
}

/* Get a C-contiguous buffer of ``ndim`` dimensions and kind ``want`` (-2: uint8 or uint16). */
static int
get(PyObject *obj, Py_buffer *b, int writable, int ndim, int want, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, b, flags) < 0) {
        return -1;
    }
    int k = kind_of(b);
    if (b->ndim != ndim || (want == -2 ? (k != 0 && k != 1) : k != want)) {
        PyErr_Format(PyExc_TypeError, "%s: wrong dtype or number of dimensions (%d)", name, b->ndim);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* floorf(u), exactly, without a libm call (x86-64's baseline has no rounding instruction) and
 * with no branch (the loops vectorise): from |u| = 2^23 on every float is an integer. */
static inline float
floor_exact(float u) {
    const int big = !(fabsf(u) < 8388608.0f);
    const float v = big ? 0.0f : u;
    float t = (float)(int32_t)v;
    t = t > v ? t - 1.0f : t;
    return big ? u : t;
}

/* rintf(v) (round half to even) clipped to [0, hi] (hi < 2^22), exactly, without a libm call:
 * below 2^22 adding and subtracting 1.5 * 2^23 rounds in the nearest-even mode (not folded:
 * no -ffast-math); beyond, v clips to 0 or hi however it is rounded. */
static inline float
rint_clip(float v, float hi) {
    const float magic = 12582912.0f;
    float t = v + magic;
    float r = fabsf(v) < 4194304.0f ? t - magic : v;
    return r < 0.0f ? 0.0f : (r > hi ? hi : r);
}

static void
load_row(const void *p, int kind, Py_ssize_t base, Py_ssize_t w, float *g) {
    if (kind == 0) {
        const uint8_t *q = (const uint8_t *)p + base;
        for (Py_ssize_t x = 0; x < w; x++) {
            g[x] = (float)q[x];
        }
    } else {
        const uint16_t *q = (const uint16_t *)p + base;
        for (Py_ssize_t x = 0; x < w; x++) {
            g[x] = (float)q[x];
        }
    }
}

/* The values of a row rounded (rintf) and clipped into the dtype. */
static void
store_row(void *p, int kind, Py_ssize_t base, Py_ssize_t w, const float *v) {
    if (kind == 0) {
        uint8_t *q = (uint8_t *)p + base;
        for (Py_ssize_t x = 0; x < w; x++) {
            q[x] = (uint8_t)rint_clip(v[x], 255.0f);
        }
    } else {
        uint16_t *q = (uint16_t *)p + base;
        for (Py_ssize_t x = 0; x < w; x++) {
            q[x] = (uint16_t)rint_clip(v[x], 65535.0f);
        }
    }
}

/* The side weights of a row: table[(int)((u - floor(u)) * 1024 + 0.5)], u = col[x] + row. */
static void
row_weights(Py_ssize_t w, const float *col, float row, const float *table, int32_t *ix, float *a) {
    for (Py_ssize_t x = 0; x < w; x++) {
        float u = col[x] + row;
        u = u - floor_exact(u);
        float idx = u * 1024.0f;
        idx = idx + 0.5f;
        ix[x] = (int32_t)idx;
    }
    for (Py_ssize_t x = 0; x < w; x++) {
        a[x] = table[ix[x]];
    }
}

/* The x pass of row y into g1: g + a (left + right - 2 g), the border pixels repeated. */
static void
x_pass(const void *src, int kind, Py_ssize_t w, Py_ssize_t y, const float *colx, float rowx,
       const float *table, float *g, int32_t *ix, float *a, float *g1) {
    load_row(src, kind, y * w, w, g);
    row_weights(w, colx, rowx, table, ix, a);
    g1[0] = g[0] + (g[1] - g[0]) * a[0];
    for (Py_ssize_t x = 1; x < w - 1; x++) {
        float lap = g[x - 1] + g[x + 1];
        lap = lap - 2.0f * g[x];
        lap = lap * a[x];
        g1[x] = g[x] + lap;
    }
    g1[w - 1] = g[w - 1] + (g[w - 2] - g[w - 1]) * a[w - 1];
}

PyDoc_STRVAR(equalise_doc,
"equalise(src, out, coeffs, table)\n--\n\n"
"The resampling-noise equalisation of ``src`` (uint8/uint16 (h, w), h, w >= 2) into ``out``\n"
"(same dtype and shape), rounded and clipped; ``coeffs`` = (r0x, r1x, cx, r0y, r1y, cy), float32\n"
"values: the fraction of axis a at (x, y) is u - floor(u), u = x r0a + (y r1a + ca); ``table``:\n"
"the 1025 float32 side weights.");

static PyObject *
equalise(PyObject *self, PyObject *args) {
    PyObject *src_obj, *out_obj, *table_obj;
    float c[6];
    if (!PyArg_ParseTuple(args, "OO(ffffff)O:equalise", &src_obj, &out_obj, &c[0], &c[1], &c[2], &c[3], &c[4],
                          &c[5], &table_obj)) {
        return NULL;
    }
    Py_buffer src, out, tab;
    if (get(src_obj, &src, 0, 2, -2, "src") < 0) {
        return NULL;
    }
    if (get(out_obj, &out, 1, 2, kind_of(&src), "out") < 0) {
        PyBuffer_Release(&src);
        return NULL;
    }
    if (get(table_obj, &tab, 0, 1, 2, "table") < 0) {
        PyBuffer_Release(&src);
        PyBuffer_Release(&out);
        return NULL;
    }
    const Py_ssize_t h = src.shape[0], w = src.shape[1];
    const int kind = kind_of(&src);
    PyObject *result = NULL;
    float *buf = NULL;
    if (h < 2 || w < 2 || out.shape[0] != h || out.shape[1] != w || tab.shape[0] != 1025) {
        PyErr_SetString(PyExc_ValueError, "equalise: src and out of one shape (h, w >= 2), a table of 1025");
        goto done;
    }
    buf = malloc((size_t)w * 9 * sizeof(float));
    if (!buf) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const float *table = tab.buf;
    float *colx = buf, *coly = buf + w, *g = buf + 2 * w, *rows[3] = {buf + 3 * w, buf + 4 * w, buf + 5 * w};
    float *a = buf + 6 * w, *res = buf + 7 * w;
    int32_t *ix = (int32_t *)(buf + 8 * w);
    for (Py_ssize_t x = 0; x < w; x++) {
        colx[x] = (float)x * c[0];
        coly[x] = (float)x * c[3];
    }
    /* rows[y % 3] holds the x pass of row y */
    x_pass(src.buf, kind, w, 0, colx, (float)0 * c[1] + c[2], table, g, ix, a, rows[0]);
    x_pass(src.buf, kind, w, 1, colx, (float)1 * c[1] + c[2], table, g, ix, a, rows[1]);
    for (Py_ssize_t y = 0; y < h; y++) {
        if (y + 1 < h && y >= 1) {
            x_pass(src.buf, kind, w, y + 1, colx, (float)(y + 1) * c[1] + c[2], table, g, ix, a, rows[(y + 1) % 3]);
        }
        const float *mid = rows[y % 3];
        const float *up = y > 0 ? rows[(y + 2) % 3] : NULL, *down = y + 1 < h ? rows[(y + 1) % 3] : NULL;
        row_weights(w, coly, (float)y * c[4] + c[5], table, ix, a);
        if (!up || !down) {  /* the border rows: the row inside repeated */
            const float *other = up ? up : down;
            for (Py_ssize_t x = 0; x < w; x++) {
                float lap = other[x] - mid[x];
                res[x] = mid[x] + lap * a[x];
            }
        } else {
            for (Py_ssize_t x = 0; x < w; x++) {
                float lap = up[x] + down[x];
                lap = lap - 2.0f * mid[x];
                lap = lap * a[x];
                res[x] = mid[x] + lap;
            }
        }
        store_row(out.buf, kind, y * w, w, res);
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    free(buf);
    PyBuffer_Release(&src);
    PyBuffer_Release(&out);
    PyBuffer_Release(&tab);
    return result;
}

/* np.pad "symmetric" index of row/column i of an axis of n (pad < n) */
static inline Py_ssize_t
sym(Py_ssize_t i, Py_ssize_t n) {
    return i < n ? i : 2 * n - 1 - i;
}

PyDoc_STRVAR(block_means_doc,
"block_means(src, k, pad, out)\n--\n\n"
"The mean of each k x k block of ``src`` (uint8/uint16 (h, w), h, w >= k) into ``out`` (float32,\n"
"(ceil(h/k), ceil(w/k)) with ``pad``: the last blocks padded symmetrically; else (h//k, w//k),\n"
"partial blocks dropped): the exact integer sum, divided in double, rounded to float32.");

static PyObject *
block_means(PyObject *self, PyObject *args) {
    PyObject *src_obj, *out_obj;
    Py_ssize_t k;
    int pad;
    if (!PyArg_ParseTuple(args, "OnpO:block_means", &src_obj, &k, &pad, &out_obj)) {
        return NULL;
    }
    Py_buffer src, out;
    if (get(src_obj, &src, 0, 2, -2, "src") < 0) {
        return NULL;
    }
    if (get(out_obj, &out, 1, 2, 2, "out") < 0) {
        PyBuffer_Release(&src);
        return NULL;
    }
    const Py_ssize_t h = src.shape[0], w = src.shape[1];
    const int kind = kind_of(&src);
    PyObject *result = NULL;
    uint64_t *cols = NULL;
    Py_ssize_t oh = pad ? (h + k - 1) / (k > 0 ? k : 1) : h / (k > 0 ? k : 1);
    Py_ssize_t ow = pad ? (w + k - 1) / (k > 0 ? k : 1) : w / (k > 0 ? k : 1);
    if (k < 1 || h < k || w < k || out.shape[0] != oh || out.shape[1] != ow) {
        PyErr_SetString(PyExc_ValueError, "block_means: need 1 <= k <= h, w and out of the blocks' shape");
        goto done;
    }
    cols = malloc((size_t)ow * k * sizeof(uint64_t));
    if (!cols) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    float *o = out.buf;
    const double n = (double)(k * k);
    for (Py_ssize_t by = 0; by < oh; by++) {
        memset(cols, 0, (size_t)ow * k * sizeof(uint64_t));
        for (Py_ssize_t r = by * k; r < (by + 1) * k; r++) {
            const Py_ssize_t row = sym(r, h) * w;
            if (kind == 0) {
                const uint8_t *p = (const uint8_t *)src.buf + row;
                for (Py_ssize_t x = 0; x < ow * k; x++) {
                    cols[x] += p[sym(x, w)];
                }
            } else {
                const uint16_t *p = (const uint16_t *)src.buf + row;
                for (Py_ssize_t x = 0; x < ow * k; x++) {
                    cols[x] += p[sym(x, w)];
                }
            }
        }
        for (Py_ssize_t bx = 0; bx < ow; bx++) {
            uint64_t s = 0;
            for (Py_ssize_t j = 0; j < k; j++) {
                s += cols[bx * k + j];
            }
            o[by * ow + bx] = (float)((double)s / n);
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    free(cols);
    PyBuffer_Release(&src);
    PyBuffer_Release(&out);
    return result;
}

PyDoc_STRVAR(linear_up2_doc,
"linear_up2(small, out, iy0, iy1, wy, wy1, ix0, ix1, wx, wx1)\n--\n\n"
"``small`` (float32 (m, n)) interpolated into ``out`` (float32 (h, w)): along y row\n"
"small[iy0] * wy1 + small[iy1] * wy, then along x the same with ix0, ix1, wx, wx1 (intp\n"
"indices, float32 weights, wy1 = 1 - wy as float32).");

static PyObject *
linear_up2(PyObject *self, PyObject *args) {
    PyObject *o[10];
    if (!PyArg_ParseTuple(args, "OOOOOOOOOO:linear_up2", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9])) {
        return NULL;
    }
    Py_buffer b[10];
    static const int kinds[10] = {2, 2, 3, 3, 2, 2, 3, 3, 2, 2};
    static const char *names[10] = {"small", "out", "iy0", "iy1", "wy", "wy1", "ix0", "ix1", "wx", "wx1"};
    int got = 0;
    PyObject *result = NULL;
    float *tmp = NULL;
    for (; got < 10; got++) {
        if (get(o[got], &b[got], got == 1, got < 2 ? 2 : 1, kinds[got], names[got]) < 0) {
            goto done;
        }
    }
    const Py_ssize_t m = b[0].shape[0], n = b[0].shape[1], h = b[1].shape[0], w = b[1].shape[1];
    int ok = 1;
    for (int i = 2; i < 6; i++) {
        ok &= b[i].shape[0] == h && b[i + 4].shape[0] == w;
    }
    const int64_t *iy0 = b[2].buf, *iy1 = b[3].buf, *ix0 = b[6].buf, *ix1 = b[7].buf;
    for (Py_ssize_t y = 0; ok && y < h; y++) {
        ok &= iy0[y] >= 0 && iy0[y] < m && iy1[y] >= 0 && iy1[y] < m;
    }
    for (Py_ssize_t x = 0; ok && x < w; x++) {
        ok &= ix0[x] >= 0 && ix0[x] < n && ix1[x] >= 0 && ix1[x] < n;
    }
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "linear_up2: weights of the output's size, indices inside small");
        goto done;
    }
    tmp = malloc((size_t)(n > 0 ? n : 1) * sizeof(float));
    if (!tmp) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const float *s = b[0].buf, *wy = b[4].buf, *wy1 = b[5].buf, *wx = b[8].buf, *wx1 = b[9].buf;
    float *out = b[1].buf;
    for (Py_ssize_t y = 0; y < h; y++) {
        const float *lo = s + iy0[y] * n, *hi = s + iy1[y] * n;
        for (Py_ssize_t j = 0; j < n; j++) {
            float a = lo[j] * wy1[y], c = hi[j] * wy[y];
            tmp[j] = a + c;
        }
        float *row = out + y * w;
        for (Py_ssize_t x = 0; x < w; x++) {
            float a = tmp[ix0[x]] * wx1[x], c = tmp[ix1[x]] * wx[x];
            row[x] = a + c;
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    free(tmp);
    while (got > 0) {
        PyBuffer_Release(&b[--got]);
    }
    return result;
}

PyDoc_STRVAR(subtract_level_doc,
"subtract_level(src, blur, level, out)\n--\n\n"
"``out`` = rint((src - blur) + level) clipped to the dtype (float32 arithmetic); ``src`` and\n"
"``out`` uint8/uint16 of one dtype, ``blur`` float32, all (h, w); ``level`` a float32 value.");

static PyObject *
subtract_level(PyObject *self, PyObject *args) {
    PyObject *src_obj, *blur_obj, *out_obj;
    float level;
    if (!PyArg_ParseTuple(args, "OOfO:subtract_level", &src_obj, &blur_obj, &level, &out_obj)) {
        return NULL;
    }
    Py_buffer src, blur, out;
    if (get(src_obj, &src, 0, 2, -2, "src") < 0) {
        return NULL;
    }
    if (get(blur_obj, &blur, 0, 2, 2, "blur") < 0) {
        PyBuffer_Release(&src);
        return NULL;
    }
    if (get(out_obj, &out, 1, 2, kind_of(&src), "out") < 0) {
        PyBuffer_Release(&src);
        PyBuffer_Release(&blur);
        return NULL;
    }
    PyObject *result = NULL;
    float *row = NULL;
    const int kind = kind_of(&src);
    const Py_ssize_t h = src.shape[0], w = src.shape[1];
    if (blur.shape[0] != h || blur.shape[1] != w || out.shape[0] != h || out.shape[1] != w) {
        PyErr_SetString(PyExc_ValueError, "subtract_level: src, blur and out of one shape");
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    row = malloc((size_t)w * sizeof(float));
    if (row) {
        for (Py_ssize_t y = 0; y < h; y++) {
            const float *b = (const float *)blur.buf + y * w;
            load_row(src.buf, kind, y * w, w, row);
            for (Py_ssize_t x = 0; x < w; x++) {
                float v = row[x] - b[x];
                row[x] = v + level;
            }
            store_row(out.buf, kind, y * w, w, row);
        }
        free(row);
    }
    Py_END_ALLOW_THREADS
    result = row ? Py_NewRef(Py_None) : PyErr_NoMemory();
done:
    PyBuffer_Release(&src);
    PyBuffer_Release(&blur);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"equalise", equalise, METH_VARARGS, equalise_doc},
    {"block_means", block_means, METH_VARARGS, block_means_doc},
    {"linear_up2", linear_up2, METH_VARARGS, linear_up2_doc},
    {"subtract_level", subtract_level, METH_VARARGS, subtract_level_doc},
    {NULL, NULL, 0, NULL},
};

static PyModuleDef_Slot slots[] = {
#ifdef Py_mod_multiple_interpreters
    {Py_mod_multiple_interpreters, Py_MOD_PER_INTERPRETER_GIL_SUPPORTED},
#endif
#ifdef Py_mod_gil
    {Py_mod_gil, Py_MOD_GIL_NOT_USED},
#endif
    {0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "grindstack._slab",
    .m_doc = "The volume slab's per-slice passes, fused (see grindstack.imaging).",
    .m_size = 0,
    .m_methods = methods,
    .m_slots = slots,
};

PyMODINIT_FUNC
PyInit__slab(void) {
    return PyModuleDef_Init(&module);
}
