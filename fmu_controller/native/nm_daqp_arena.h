/* DAQP's memory during one solve, from an arena the QP keeps (nm_daqp_arena.c).
 *
 * daqp_quadprog allocates its workspace per call and frees it before it returns, as the daqp
 * package's daqp.solve does (so it runs the same code): 17 allocations and 20 frees per step,
 * measured. In an importer's process the C library's allocator is shared with everything else and
 * cold when the step comes (in the fmpy closed loop malloc and free were about a tenth of the step,
 * measured with perf), so DAQP is compiled with malloc, calloc and free renamed to the functions
 * below (native_fmu.DAQP_ALLOCATOR): while an arena is current they hand out its blocks, else they
 * are the C library's. The arithmetic is untouched; only where the workspace lives changes. */
#ifndef NM_DAQP_ARENA_H
#define NM_DAQP_ARENA_H

#include <stddef.h>

typedef struct nm_daqp_arena {
  unsigned char *base;
  size_t cap, used, need;  /* need: the bytes this call asked for (the next capacity) */
} nm_daqp_arena;

/* Make `arena` this thread's current one, empty; nm_daqp_arena_end makes none current and grows
 * the arena to what the call needed (blocks that did not fit came from malloc), so the next call
 * fits. DAQP must have freed everything it allocated before end (daqp_quadprog does). */
void nm_daqp_arena_begin(nm_daqp_arena *arena);
void nm_daqp_arena_end(nm_daqp_arena *arena);
void nm_daqp_arena_free(nm_daqp_arena *arena);

void *nm_daqp_malloc(size_t size);
void *nm_daqp_calloc(size_t count, size_t size);
void nm_daqp_free(void *p);

#endif
