/* The arena of nm_daqp_arena.h. Two FMU instances may step in two threads: the current arena is
 * per thread. */
#include "nm_daqp_arena.h"

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <malloc.h>
#endif

#define ALIGN 64  /* a cache line; malloc's 16 would do for DAQP's doubles */

/* posix_memalign and free; Windows has no posix_memalign, its aligned blocks go back with _aligned_free. */
static void *aligned_block(size_t size) {
#ifdef _WIN32
  return _aligned_malloc(size, ALIGN);
#else
  void *p = NULL;
  return posix_memalign(&p, ALIGN, size) == 0 ? p : NULL;
#endif
}

static void free_block(void *p) {
#ifdef _WIN32
  _aligned_free(p);
#else
  free(p);
#endif
}

static __thread nm_daqp_arena *current;

static size_t rounded(size_t size) { return (size + ALIGN - 1) / ALIGN * ALIGN; }

static int owns(const nm_daqp_arena *a, const void *p) {
  uintptr_t u = (uintptr_t)p, b = (uintptr_t)a->base;
  return a->base != NULL && u >= b && u < b + a->cap;
}

void nm_daqp_arena_begin(nm_daqp_arena *arena) {
  current = arena;
  arena->used = arena->need = 0;
}

void nm_daqp_arena_end(nm_daqp_arena *arena) {
  current = NULL;
  if (arena->need <= arena->cap) return;
  /* Room for this call and a quarter more, for steps that keep more rows. */
  size_t cap = arena->need + arena->need / 4;
  void *p = aligned_block(cap);
  if (!p) return;  /* none: the next call uses malloc again */
  free_block(arena->base);
  arena->base = p;
  arena->cap = cap;
}

void nm_daqp_arena_free(nm_daqp_arena *arena) {
  free_block(arena->base);
  memset(arena, 0, sizeof *arena);
}

void *nm_daqp_malloc(size_t size) {
  nm_daqp_arena *a = current;
  if (!a) return malloc(size);
  size_t step = rounded(size ? size : 1);
  a->need += step;
  if (a->base && a->used + step <= a->cap) {
    void *p = a->base + a->used;
    a->used += step;
    return p;
  }
  return malloc(size);
}

void *nm_daqp_calloc(size_t count, size_t size) {
  if (size && count > SIZE_MAX / size) return NULL;
  void *p = nm_daqp_malloc(count * size);
  if (p) memset(p, 0, count * size);
  return p;
}

void nm_daqp_free(void *p) {
  if (current && owns(current, p)) return;  /* goes with the arena */
  free(p);
}
