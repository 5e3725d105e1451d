// In-memory files for the weight-file fuzzers. The readers under test take a MappedFile
// (core/mapped_file.h) or a path; the fuzz build links in_memory_file.cc in place of
// core/mapped_file.cc, so MappedFile::Open(path) returns the bytes set here for that path.
#ifndef SM4DEPTH_FUZZ_IN_MEMORY_FILE_H_
#define SM4DEPTH_FUZZ_IN_MEMORY_FILE_H_

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>

#include "mapped_file.h"

namespace sm4depth::fuzz {

// Makes `path` a file holding these bytes (replacing what it held) for MappedFile::Open.
void SetInMemoryFile(const std::string& path, const uint8_t* data, size_t size);

// SetInMemoryFile, then MappedFile::Open: never fails.
std::shared_ptr<const MappedFile> OpenInMemoryFile(const std::string& path, const uint8_t* data,
                                                   size_t size);

}  // namespace sm4depth::fuzz

#endif  // SM4DEPTH_FUZZ_IN_MEMORY_FILE_H_
