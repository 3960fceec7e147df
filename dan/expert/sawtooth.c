/* The sawtooth upper bound over the FIB planes for the point-based solver (pointbased.py), one
 * call for a batch of beliefs: the numpy version's result, without its per-call overhead of some
 * twenty small array operations (most of a trial step on small models such as network).
 *
 * For each belief b (row i of B, over the sorted states Uc) and each stored point j (a belief b_j
 * with its upper bound v_j and FIB plane values q_j(a) = b_j . Q_FIB(., a)):
 *     r_ij = min over s in supp b_j of b(s) / b_j(s)
 *     bound_ij = r_ij v_j + max_a (b . Q_a - r_ij q_j(a))
 * and best_i = min(best_i, max_a b . Q_a, min_j bound_ij). A point whose support leaves Uc has
 * r_ij = 0 for every row (nothing to gain) and is skipped. Pairs are screened as in the numpy
 * version: bound_ij >= fib_i + min(v_j - max_a q_j(a), 0) b(m_j) / b_j(m_j) at b_j's top state m_j,
 * so a pair whose screen cannot beat best_i is not computed. Returns 0, or 1 when out of memory.
 */
#include <math.h>
#include <stdlib.h>

/* bound_ij for row b (over Uc) with its plane values bq, point j; +inf when r_ij = 0. */
static double point_bound(const double *b, const double *bq, int u, int A, int S, const long *Uc, long j,
                          const double *pts, const double *pval, const double *pq) {
    const double *p = pts + (size_t)j * S;
    double r = -1.0;
    for (int c = 0; c < u; c++) {
        double pc = p[Uc[c]];
        if (pc > 0.0) {
            double x = b[c] / pc;
            if (r < 0.0 || x < r) r = x;
        }
    }
    if (r <= 0.0) return INFINITY;
    const double *qj = pq + (size_t)j * A;
    double mx = bq[0] - r * qj[0];
    for (int a = 1; a < A; a++) {
        double x = bq[a] - r * qj[a];
        if (x > mx) mx = x;
    }
    return r * pval[j] + mx;
}

int dan_sawtooth(int n, int u, int k, int A, int S, const double *B, const long *Uc, const double *Qup,
                 const long *pid, const double *pts, const double *pval, const double *pq, const long *pmax,
                 const double *pmaxv, const long *pnsup, long *col_of, double *best) {
    size_t kk = (size_t)(k > 0 ? k : 1);
    double *BQ = malloc(sizeof(double) * (size_t)n * (A + 1));
    long *keep = malloc(sizeof(long) * kk);
    double *coef = malloc(sizeof(double) * kk);
    double *screen = malloc(sizeof(double) * kk);
    if (!BQ || !keep || !coef || !screen) {
        free(BQ); free(keep); free(coef); free(screen);
        return 1;
    }
    double *fib = BQ + (size_t)n * A;
    for (int c = 0; c < u; c++) col_of[Uc[c]] = c;
    for (int i = 0; i < n; i++) {
        double *bq = BQ + (size_t)i * A;
        for (int a = 0; a < A; a++) bq[a] = 0.0;
        for (int c = 0; c < u; c++) {
            double w = B[(size_t)i * u + c];
            if (w == 0.0) continue;
            const double *q = Qup + (size_t)Uc[c] * A;
            for (int a = 0; a < A; a++) bq[a] += w * q[a];
        }
        double f = bq[0];
        for (int a = 1; a < A; a++) if (bq[a] > f) f = bq[a];
        fib[i] = f;
        if (f < best[i]) best[i] = f;
    }
    /* Points usable here: top state in Uc and the whole support inside Uc. */
    int m = 0;
    for (int t = 0; t < k; t++) {
        long j = pid[t];
        if (col_of[pmax[j]] < 0) continue;
        const double *p = pts + (size_t)j * S;
        long cnt = 0;
        for (int c = 0; c < u; c++) cnt += p[Uc[c]] > 0.0;
        if (cnt != pnsup[j]) continue;
        double qm = pq[(size_t)j * A];
        for (int a = 1; a < A; a++) if (pq[(size_t)j * A + a] > qm) qm = pq[(size_t)j * A + a];
        coef[m] = pval[j] - qm < 0.0 ? pval[j] - qm : 0.0;
        keep[m++] = j;
    }
    for (int i = 0; i < n; i++) {
        const double *b = B + (size_t)i * u;
        const double *bq = BQ + (size_t)i * A;
        double bi = best[i];
        /* The most promising point first (smallest screen), so the screen prunes the rest early. */
        int first = -1;
        for (int t = 0; t < m; t++) {
            screen[t] = fib[i] + coef[t] * b[col_of[pmax[keep[t]]]] / pmaxv[keep[t]];
            if (first < 0 || screen[t] < screen[first]) first = t;
        }
        if (first < 0) continue;
        double v = point_bound(b, bq, u, A, S, Uc, keep[first], pts, pval, pq);
        if (v < bi) bi = v;
        for (int t = 0; t < m; t++) {
            if (t == first || screen[t] >= bi - 1e-12) continue;
            v = point_bound(b, bq, u, A, S, Uc, keep[t], pts, pval, pq);
            if (v < bi) bi = v;
        }
        best[i] = bi;
    }
    for (int c = 0; c < u; c++) col_of[Uc[c]] = -1;
    free(BQ); free(keep); free(coef); free(screen);
    return 0;
}
