/* Mutual-best pairs between projected points and keypoints within a pixel radius: the inner loop of
 * matching by projection (pram.localization.radius_search has the Python side and the doc).
 *
 * best(uv, kp_xy, p, q, dim, radius, min_sim, use_desc, cell, best_kp, best_pt)
 *   uv (M, 2) float64, kp_xy (N, 2) float64, p (M, dim) / q (N, dim) float32 unit rows (ignored
 *   unless use_desc), cell >= radius; writes best_kp (M,) and best_pt (N,) int64: each point's best
 *   keypoint and each keypoint's best point, -1 for none. Ties go to the lower index.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static int get_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t bytes, int writable, const char *name) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (view->len < bytes) {
        PyErr_Format(PyExc_ValueError, "%s holds %zd bytes, %zd needed", name, view->len, bytes);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static void search(const double *uv, Py_ssize_t M, const double *kp, Py_ssize_t N, const float *p,
                   const float *q, Py_ssize_t dim, double radius, double min_sim, int use_desc, double cell,
                   int64_t *best_kp, int64_t *best_pt, int64_t *order, int64_t *count, Py_ssize_t nx,
                   Py_ssize_t ny, double x0, double y0, double *kx, double *ky, float *qs, double *score_kp,
                   double *score_pt, int64_t *fill, int64_t *key) {
    Py_ssize_t cells = nx * ny;
    memset(count, 0, (size_t)(cells + 1) * sizeof(int64_t));
    for (Py_ssize_t j = 0; j < N; j++) {
        Py_ssize_t c = (Py_ssize_t)((kp[2 * j] - x0) / cell) * ny + (Py_ssize_t)((kp[2 * j + 1] - y0) / cell);
        order[j] = c;  /* the key for now */
        count[c + 1]++;
    }
    for (Py_ssize_t c = 0; c < cells; c++) count[c + 1] += count[c];
    /* counting sort, stable; the keypoints' rows copied in cell order so a cell's rows are contiguous */
    memcpy(fill, count, (size_t)cells * sizeof(int64_t));
    memcpy(key, order, (size_t)N * sizeof(int64_t));
    for (Py_ssize_t j = 0; j < N; j++) order[fill[key[j]]++] = j;
    for (Py_ssize_t k = 0; k < N; k++) {
        int64_t j = order[k];
        kx[k] = kp[2 * j];
        ky[k] = kp[2 * j + 1];
        if (use_desc) memcpy(qs + k * dim, q + j * dim, (size_t)dim * sizeof(float));
    }
    for (Py_ssize_t i = 0; i < M; i++) { best_kp[i] = -1; score_kp[i] = -INFINITY; }
    for (Py_ssize_t j = 0; j < N; j++) { best_pt[j] = -1; score_pt[j] = -INFINITY; }
    double r2 = radius * radius;
    for (Py_ssize_t i = 0; i < M; i++) {
        double u = uv[2 * i], v = uv[2 * i + 1];
        Py_ssize_t cx = (Py_ssize_t)((u - x0) / cell), cy = (Py_ssize_t)((v - y0) / cell);
        const float *pi = p + i * dim;
        for (Py_ssize_t gx = cx > 0 ? cx - 1 : 0; gx <= cx + 1 && gx < nx; gx++) {
            for (Py_ssize_t gy = cy > 0 ? cy - 1 : 0; gy <= cy + 1 && gy < ny; gy++) {
                Py_ssize_t c = gx * ny + gy;
                for (int64_t k = count[c]; k < count[c + 1]; k++) {
                    double dx = u - kx[k], dy = v - ky[k];
                    double d2 = dx * dx + dy * dy;
                    if (d2 > r2) continue;
                    double s;
                    if (use_desc) {
                        const float *qk = qs + k * dim;
                        /* eight running sums: independent lanes the compiler can keep in one vector */
                        float a[8] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
                        Py_ssize_t d = 0;
                        for (; d + 8 <= dim; d += 8)
                            for (int l = 0; l < 8; l++) a[l] += pi[d + l] * qk[d + l];
                        float acc = ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
                        for (; d < dim; d++) acc += pi[d] * qk[d];
                        s = (double)acc;
                        if (s < min_sim) continue;
                    } else {
                        s = -sqrt(d2);
                    }
                    int64_t j = order[k];
                    if (s > score_kp[i] || (s == score_kp[i] && j < best_kp[i])) { score_kp[i] = s; best_kp[i] = j; }
                    if (s > score_pt[j] || (s == score_pt[j] && i < best_pt[j])) { score_pt[j] = s; best_pt[j] = i; }
                }
            }
        }
    }
}

static PyObject *best(PyObject *self, PyObject *args) {
    PyObject *o_uv, *o_kp, *o_p, *o_q, *o_bk, *o_bp;
    Py_ssize_t dim;
    double radius, min_sim, cell;
    int use_desc;
    if (!PyArg_ParseTuple(args, "OOOOnddpdOO", &o_uv, &o_kp, &o_p, &o_q, &dim, &radius, &min_sim, &use_desc,
                          &cell, &o_bk, &o_bp))
        return NULL;
    Py_buffer b_uv, b_kp, b_p, b_q, b_bk, b_bp;
    if (get_buffer(o_uv, &b_uv, 0, 0, "uv") < 0) return NULL;
    Py_ssize_t M = b_uv.len / (2 * (Py_ssize_t)sizeof(double));
    if (get_buffer(o_kp, &b_kp, 0, 0, "kp_xy") < 0) { PyBuffer_Release(&b_uv); return NULL; }
    Py_ssize_t N = b_kp.len / (2 * (Py_ssize_t)sizeof(double));
    Py_ssize_t pd = use_desc ? dim : 0;
    if (get_buffer(o_p, &b_p, M * pd * (Py_ssize_t)sizeof(float), 0, "p") < 0) goto fail2;
    if (get_buffer(o_q, &b_q, N * pd * (Py_ssize_t)sizeof(float), 0, "q") < 0) goto fail3;
    if (get_buffer(o_bk, &b_bk, M * (Py_ssize_t)sizeof(int64_t), 1, "best_kp") < 0) goto fail4;
    if (get_buffer(o_bp, &b_bp, N * (Py_ssize_t)sizeof(int64_t), 1, "best_pt") < 0) goto fail5;
    if (M > 0 && N > 0) {
        const double *uv = (const double *)b_uv.buf, *kp = (const double *)b_kp.buf;
        double x0 = uv[0], y0 = uv[1], x1 = uv[0], y1 = uv[1];
        for (Py_ssize_t i = 0; i < M; i++) {
            x0 = fmin(x0, uv[2 * i]); x1 = fmax(x1, uv[2 * i]); y0 = fmin(y0, uv[2 * i + 1]); y1 = fmax(y1, uv[2 * i + 1]);
        }
        for (Py_ssize_t j = 0; j < N; j++) {
            x0 = fmin(x0, kp[2 * j]); x1 = fmax(x1, kp[2 * j]); y0 = fmin(y0, kp[2 * j + 1]); y1 = fmax(y1, kp[2 * j + 1]);
        }
        Py_ssize_t nx = (Py_ssize_t)((x1 - x0) / cell) + 1, ny = (Py_ssize_t)((y1 - y0) / cell) + 1;
        int64_t *order = (int64_t *)malloc((size_t)N * sizeof(int64_t));
        int64_t *count = (int64_t *)malloc((size_t)(nx * ny + 1) * sizeof(int64_t));
        double *kx = (double *)malloc((size_t)N * sizeof(double)), *ky = (double *)malloc((size_t)N * sizeof(double));
        float *qs = (float *)malloc((size_t)(N * (pd > 0 ? pd : 1)) * sizeof(float));
        double *score_kp = (double *)malloc((size_t)M * sizeof(double));
        double *score_pt = (double *)malloc((size_t)N * sizeof(double));
        int64_t *fill = (int64_t *)malloc((size_t)(nx * ny) * sizeof(int64_t));
        int64_t *key = (int64_t *)malloc((size_t)N * sizeof(int64_t));
        if (!order || !count || !kx || !ky || !qs || !score_kp || !score_pt || !fill || !key) {
            free(order); free(count); free(kx); free(ky); free(qs); free(score_kp); free(score_pt); free(fill); free(key);
            PyErr_NoMemory();
            goto fail6;
        }
        Py_BEGIN_ALLOW_THREADS
        search(uv, M, kp, N, (const float *)b_p.buf, (const float *)b_q.buf, pd, radius, min_sim, use_desc, cell,
               (int64_t *)b_bk.buf, (int64_t *)b_bp.buf, order, count, nx, ny, x0, y0, kx, ky, qs, score_kp,
               score_pt, fill, key);
        Py_END_ALLOW_THREADS
        free(order); free(count); free(kx); free(ky); free(qs); free(score_kp); free(score_pt); free(fill); free(key);
    }
    PyBuffer_Release(&b_bp); PyBuffer_Release(&b_bk); PyBuffer_Release(&b_q); PyBuffer_Release(&b_p);
    PyBuffer_Release(&b_kp); PyBuffer_Release(&b_uv);
    Py_RETURN_NONE;
fail6: PyBuffer_Release(&b_bp);
fail5: PyBuffer_Release(&b_bk);
fail4: PyBuffer_Release(&b_q);
fail3: PyBuffer_Release(&b_p);
fail2: PyBuffer_Release(&b_kp); PyBuffer_Release(&b_uv);
    return NULL;
}

static PyMethodDef methods[] = {
    {"best", best, METH_VARARGS, "each point's best keypoint and each keypoint's best point within a radius"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_radius_search", NULL, -1, methods};

PyMODINIT_FUNC PyInit__radius_search(void) { return PyModule_Create(&module); }
