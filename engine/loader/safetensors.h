// safetensors files: a zero-copy reader over mmap, sharded checkpoints through an index JSON, and a
// streaming writer.
//
// File format (https://github.com/huggingface/safetensors): an 8-byte little-endian header length
// N, N bytes of UTF-8 JSON (padded with spaces), then the data section. The JSON maps each tensor
// name to {"dtype", "shape", "data_offsets": [begin, end]} (offsets relative to the data section)
// and may hold "__metadata__", a string -> string map.
//
// The reader is as strict as the reference implementation: every size and offset is checked with
// overflow-safe arithmetic, tensors must tile the data section exactly (no overlap, no gap, the last
// tensor ends at the end of the file), duplicate names are rejected. Only F32, BF16 and F16 tensors
// can be read; other safetensors dtypes are understood well enough to validate the file, and
// asking for such a tensor is an error naming it and its dtype.
//
// Tensors returned by Get() view the mapping (it lives as long as any tensor does) and are
// read-only: the file is mapped PROT_READ, so writing through one faults. A tensor whose data is not
// aligned to its element size (possible only in files whose header is not padded to 8 bytes) is
// copied into aligned host memory instead. Truncating a file while it is mapped is not supported
// (the kernel raises SIGBUS); checkpoint files are treated as immutable.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/functional/function_ref.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"
#include "engine/core/tensor.h"

namespace blurr {

// "__metadata__" of a safetensors header.
using SafetensorsMetadata = std::map<std::string, std::string>;

// Largest header the reader accepts (the reference implementation's limit).
inline constexpr uint64_t kSafetensorsMaxHeaderBytes = 100'000'000;

// One tensor of a safetensors header.
struct SafetensorsEntry {
  std::string name;
  std::string dtype_name;      // as written in the file: "F32", "BF16", "I64", ...
  std::optional<DType> dtype;  // set for the readable dtypes F32, BF16, F16
  Shape shape;
  uint64_t data_begin = 0;  // byte range within the data section
  uint64_t data_end = 0;
};

class MappedFile;

// One safetensors file, memory-mapped.
class SafetensorsFile {
 public:
  // Maps and validates `path`. Errors name the file and the offending tensor.
  static absl::StatusOr<std::unique_ptr<SafetensorsFile>> Open(const std::string& path);

  ~SafetensorsFile();
  SafetensorsFile(const SafetensorsFile&) = delete;
  SafetensorsFile& operator=(const SafetensorsFile&) = delete;

  const std::string& path() const { return path_; }
  // Entries in data order.
  const std::vector<SafetensorsEntry>& entries() const { return entries_; }
  const SafetensorsMetadata& metadata() const { return metadata_; }
  // The header JSON as stored (padding included).
  absl::string_view header_json() const;
  uint64_t file_bytes() const;

  // nullptr when the file has no tensor `name`.
  const SafetensorsEntry* Find(absl::string_view name) const;
  // A host tensor viewing the file. NotFound for an unknown name; InvalidArgument for a dtype other
  // than F32, BF16, F16.
  absl::StatusOr<Tensor> Get(absl::string_view name) const;

 private:
  SafetensorsFile() = default;

  std::string path_;
  std::shared_ptr<MappedFile> mapping_;
  std::shared_ptr<Storage> data_;  // the data section, borrowed from mapping_
  uint64_t header_bytes_ = 0;
  std::vector<SafetensorsEntry> entries_;
  absl::flat_hash_map<std::string, size_t> index_;  // name -> entries_ position
  SafetensorsMetadata metadata_;
};

// The tensors of a checkpoint directory: one file, or shards listed by an index JSON
// (`{"metadata": {...}, "weight_map": {"tensor name": "shard file name", ...}}`, shard names
// relative to the index's directory). Each shard is opened once. Every tensor listed in the index
// must be in its shard, and every tensor of a shard must be listed for that shard.
class SafetensorsSet {
 public:
  // `<dir>/model.safetensors` when it exists (it wins over an index, as in transformers), else
  // `<dir>/model.safetensors.index.json`; NotFound when neither exists.
  static absl::StatusOr<std::unique_ptr<SafetensorsSet>> OpenDirectory(const std::string& dir);
  static absl::StatusOr<std::unique_ptr<SafetensorsSet>> OpenFile(const std::string& path);
  static absl::StatusOr<std::unique_ptr<SafetensorsSet>> OpenIndex(const std::string& index_path);

  // The opened files (one, or the shards in name order).
  const std::vector<std::unique_ptr<SafetensorsFile>>& files() const { return files_; }
  // Every tensor name, sorted.
  std::vector<std::string> names() const;
  size_t size() const { return where_.size(); }
  // The file holding `name`, or nullptr.
  const SafetensorsFile* FileOf(absl::string_view name) const;
  const SafetensorsEntry* Find(absl::string_view name) const;
  absl::StatusOr<Tensor> Get(absl::string_view name) const;
  // Where the tensors came from: the file path or the index path.
  const std::string& source() const { return source_; }

 private:
  SafetensorsSet() = default;

  std::string source_;
  std::vector<std::unique_ptr<SafetensorsFile>> files_;
  absl::flat_hash_map<std::string, size_t> where_;  // name -> files_ position
};

// --- Writing ---------------------------------------------------------------------------------

// Name, dtype and shape of a tensor to write (F32, BF16, F16, I32 or U8).
struct SafetensorsTensorInfo {
  std::string name;
  DType dtype = DType::kF32;
  Shape shape;
};

// Receives the bytes of one tensor during WriteSafetensorsStreaming.
class SafetensorsSink {
 public:
  virtual ~SafetensorsSink() = default;
  virtual absl::Status Append(const void* data, size_t bytes) = 0;
};

// Writes `tensors`. The header (entries in the given order, padded with spaces to a multiple of 8
// bytes) is written first from the infos alone. The data section holds the tensors by decreasing
// element size, otherwise in the given order, so every tensor is aligned to its element size;
// `produce(i, sink)` is called once per tensor in that data order and must Append exactly the bytes
// of tensor i (row-major, little-endian), in as many pieces as it likes, so no tensor need be in
// memory whole. The file is written to `<path>.tmp` and renamed into place when complete; on error
// nothing is left behind.
absl::Status WriteSafetensorsStreaming(
    const std::string& path, absl::Span<const SafetensorsTensorInfo> tensors,
    const SafetensorsMetadata& metadata,
    absl::FunctionRef<absl::Status(size_t index, SafetensorsSink& sink)> produce);

// Writes host tensors (contiguous, any of the dtypes above) in the given order.
absl::Status WriteSafetensors(const std::string& path,
                              absl::Span<const std::pair<std::string, Tensor>> tensors,
                              const SafetensorsMetadata& metadata);

// "F32", "BF16", "F16", "I32", "U8".
absl::string_view SafetensorsDTypeName(DType dtype);

}  // namespace blurr
