"""Numba settings shared by the compiled kernels.

``PARALLEL`` is the ``parallel=`` option of the particle kernels: only their explicit
``nb.prange`` loops run in parallel. Numba's other parallel transforms (whole-array numpy
expressions, reductions such as ``a.sum()``, slice assignments, fusion) are off: the kernels'
array expressions are an output's ``np.zeros`` or a small per-block scratch array, which
gain nothing from a thread team, and each transform costs compile time. Measured (fourteenth
session, one kernel at a time on a cold cache, dam_break_2d's arguments): ``collide``
3.7 -> 2.5-3.3 s, ``gradient`` 3.8 -> 3.1 s; run time at 5 k particles the same (0.50 against
0.52 ms, 0.74 against 0.76 ms for the divergence).

``unsigned`` gives an index array to the kernels as unsigned integers: numba tests every signed
index for a negative value (Python's wraparound, ``a[-1]``) and adds the length where it is, on
every access; an unsigned index needs no test. Measured (fifteenth session, eq 41's matrix at
5.5 k unknowns, 153 k entries, one thread): q = A p took 228 us with int64 row pointers and
int32 columns, 162 us with uint32 columns, 95 us with both unsigned (scipy's C++ loop 130 us);
the same bits. For the same reason a loop over a block of rows or particles whose start is
computed (``lo = (n * c) // CHUNKS``) runs as ``range(np.uint64(lo), np.uint64(hi))``: numba does
not know such a start is non-negative, and tests every access through the loop variable.

``FASTMATH`` is the ``fastmath=`` option of the kernels whose inner loop runs over a row of the
neighbour list or of a sparse matrix. It lets LLVM reorder a loop's floating-point sums
(``reassoc``, with ``nsz``: the sign of a zero sum is not kept) and fuse a multiply with an add
(``contract``), which is what it needs to run such a loop four pairs at a time in the AVX2
registers: a sum carried from one pair to the next is otherwise a chain that only one pair at a
time can advance. The flags that would change results beyond rounding are left out: no ``nnan`` /
``ninf`` (the NaN checks stay exact), no ``arcp`` / ``afn`` (divisions and square roots stay
correctly rounded). The loops written for it have no branch inside: a pair beyond the radius, or
a neighbour outside ``src``, adds a selected zero (``weight_r2``). Measured (twenty-fifth
session, the viscous Laplacian at 2D 5 k on captured arguments, two threads): 695-735 us with
the branches and without the flag, 230-264 us written for it. The sums are then taken in another
order, fixed by the compiled code: the results change at rounding level (about 1e-16 of the
largest value) and are still the same on every run and on any thread count, but may differ in
the last bits on a CPU with other vector registers.
"""

import numba as nb
import numpy as np

FASTMATH = {"reassoc", "nsz", "contract"}  # a set: numba takes a bool, a dict or a set

PARALLEL = {"prange": True, "fusion": False, "comprehension": False, "setitem": False, "reduction": False,
            "numpy": False, "stencil": False, "inplace_binop": False}


def unsigned(a: np.ndarray) -> np.ndarray:
    """The same non-negative index array viewed as unsigned integers of its width (no copy)."""
    return a.view(np.uint32 if a.dtype.itemsize == 4 else np.uint64)


# an unsigned 1 for positions read from unsigned views: ``k += ONE`` keeps k unsigned (uint64 plus a
# plain int is a float64 in numba, which cannot index)
ONE = np.uint64(1)

CHUNKS = 256  # blocks of particles per parallel loop, in every method (enough to balance 16 threads)
SPREAD = 101  # odd: c -> SPREAD c mod CHUNKS is a permutation of the blocks


@nb.njit(cache=True, inline="always")
def chunk_count(n):
    """Number of blocks the parallel kernels cut ``n`` particles into: scratch arrays are
    allocated once per block instead of once per particle (a heap allocation costs about
    as much as a particle's whole neighbour loop)."""
    return max(1, min(n, CHUNKS))


@nb.njit(cache=True, inline="always")
def chunk_range(c, n, nc):
    """Particles lo..hi-1 of the c-th iteration of a chunked parallel loop: block
    (SPREAD c) mod nc, so that each thread's contiguous run of iterations takes blocks spread
    over the whole particle range. The fluid is numbered first, and a kernel over the fluid
    alone would otherwise give all its work to the first thread (dam_break_3d: 31 k fluid among
    111 k particles)."""
    b = (c * SPREAD) % nc if nc == CHUNKS else c
    return b * n // nc, (b + 1) * n // nc
