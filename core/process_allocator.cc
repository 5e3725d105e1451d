// Compiled into each executable that links sm4depth_process_allocator (an INTERFACE source:
// malloc_conf must be defined in the program itself, and a static library's object would be
// dropped by the linker because nothing refers to it).
#include "sm4depth/process_allocator.h"

#include <sys/types.h>

#include <cstdlib>

#if SM4DEPTH_JEMALLOC
#include <jemalloc/jemalloc.h>

// jemalloc reads this at its first allocation (before main, before any static constructor
// allocates): one arena, as RetainFreedMemory gives glibc (the network runs on the service's
// device thread, and per-thread arenas would split its working set), and freed pages never
// given back (decay -1): the page faults of first touch made matrix products 3x slower here.
// MALLOC_CONF in the environment still overrides these for an experiment.
extern "C" {
// NOLINTNEXTLINE: the name and type are jemalloc's interface.
const char* malloc_conf = "narenas:1,dirty_decay_ms:-1,muzzy_decay_ms:-1";
}
#endif

namespace sm4depth {

#if SM4DEPTH_JEMALLOC
namespace {

template <typename T>
bool Read(const char* name, T* out) {
  size_t size = sizeof(T);
  return mallctl(name, out, &size, nullptr, 0) == 0;
}

}  // namespace

HeapState ProcessHeapState() {
  HeapState state;
  // TRAP: linking libjemalloc is not enough. If libc comes before it in the program's lookup
  // order (or the linker drops it as not needed), glibc's malloc serves every allocation and
  // jemalloc sits unused. So allocate and see whether jemalloc counted it.
  uint64_t before = 0, after = 0;
  if (!Read("thread.allocated", &before)) {
    state.description = "glibc malloc (jemalloc is linked but does not answer)";
    return state;
  }
  // Through a volatile pointer: a malloc freed unused may be removed by the compiler.
  static void* volatile probe;
  probe = std::malloc(1 << 16);
  Read("thread.allocated", &after);
  std::free(probe);
  if (after < before + (1 << 16)) {
    state.description = "glibc malloc (jemalloc is linked but malloc is not its)";
    return state;
  }
  state.jemalloc = true;
  const char* version = "?";
  Read("version", &version);
  unsigned arenas = 0;
  ssize_t dirty_decay_ms = 0;
  Read("opt.narenas", &arenas);
  Read("opt.dirty_decay_ms", &dirty_decay_ms);
  state.description = std::string("jemalloc ") + version + " (" + std::to_string(arenas) +
                      (arenas == 1 ? " arena" : " arenas") +
                      (dirty_decay_ms < 0 ? ", freed memory kept)" : ", freed memory purged)");
  uint64_t epoch = 1;
  size_t epoch_size = sizeof(epoch);
  mallctl("epoch", &epoch, &epoch_size, &epoch, sizeof(epoch));  // refresh the statistics
  size_t allocated = 0, resident = 0;
  if (Read("stats.allocated", &allocated)) state.allocated_bytes = static_cast<int64_t>(allocated);
  if (Read("stats.resident", &resident)) state.resident_bytes = static_cast<int64_t>(resident);
  return state;
}
#else
HeapState ProcessHeapState() {
  HeapState state;
  state.description = "glibc malloc (built without jemalloc)";
  return state;
}
#endif

}  // namespace sm4depth
