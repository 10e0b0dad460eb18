/* C = A @ B mod 2^64 for row-major uint64 matrices (A: M x K, B: K x N, C: M x N).
 *
 * Why: torch's int64 matmul has no BLAS kernel (3-4 ns per multiply-add on this CPU), and the float64 limb
 * products of protocol.mpc.ring_matmul pay six limb multiplications per element; unsigned 64-bit arithmetic
 * wraps mod 2^64 in C, which is exactly the ring. The loop is i-k-j over a tile of ROWS rows of A and COLS
 * columns of B, so a tile of C stays in L1 and the inner loop over j vectorises (gcc -O3: AVX2 emulates the
 * 64-bit multiply with three 32-bit ones).
 */
#include <stdint.h>
#include <string.h>

#define ROWS 4
#define COLS 256

void ring_gemm(const uint64_t *restrict a, const uint64_t *restrict b, uint64_t *restrict c,
               int64_t m, int64_t k, int64_t n) {
    memset(c, 0, (size_t)(m * n) * sizeof(uint64_t));
    for (int64_t i0 = 0; i0 < m; i0 += ROWS) {
        int64_t rows = m - i0 < ROWS ? m - i0 : ROWS;
        for (int64_t j0 = 0; j0 < n; j0 += COLS) {
            int64_t cols = n - j0 < COLS ? n - j0 : COLS;
            for (int64_t p = 0; p < k; p++) {
                const uint64_t *brow = b + p * n + j0;
                for (int64_t r = 0; r < rows; r++) {
                    uint64_t x = a[(i0 + r) * k + p];
                    uint64_t *crow = c + (i0 + r) * n + j0;
                    for (int64_t j = 0; j < cols; j++) {
                        crow[j] += x * brow[j];
                    }
                }
            }
        }
    }
}
