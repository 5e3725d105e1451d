#pragma once
// The heap allocator of the programs that run the network as a service: sm4depth-server, the
// sm4depth CLI, the soak and the benchmarks link jemalloc (Debian's libjemalloc2) with one
// arena and no purging, through the CMake target sm4depth_process_allocator. Libraries do not
// choose a process's allocator: the frei0r plugin and programs that link the client library
// keep their own (glibc, tuned by RetainFreedMemory in depth_model.h).
//
// Why: with glibc's one arena and no trimming (RetainFreedMemory, needed for speed), the
// network's batch tensors (tens of MiB, a different set for every batch size) interleave with
// variable-size decode buffers and protobuf messages, and the heap's high-water mark kept
// stepping up under a random stream load: the 120 s soak measured glibc's heap at 484 -> 565
// MiB while the bytes in use stayed at 115-250 MiB (fitted resident growth 3.6 to 103 MiB over
// runs). jemalloc's size classes and extent reuse hold it flat at the same speed (docs/
// PERFORMANCE.md, docs/SECURITY.md).
#include <cstdint>
#include <string>

namespace sm4depth {

struct HeapState {
  bool jemalloc = false;        // malloc is jemalloc's (checked by allocating, not by linking)
  std::string description;      // "jemalloc 5.3.0-... (1 arena, freed memory kept)" or "glibc malloc"
  int64_t allocated_bytes = -1; // in use by the program; -1 where the allocator does not say
  int64_t resident_bytes = -1;  // the allocator's resident pages (metadata included)
};

// What serves malloc in this process, with its statistics where it has them.
HeapState ProcessHeapState();

}  // namespace sm4depth
