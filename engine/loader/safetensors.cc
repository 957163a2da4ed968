#include "engine/loader/safetensors.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>

#include "absl/container/flat_hash_set.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/core/status.h"
#include "engine/loader/json_util.h"
#include "nlohmann/json.hpp"

namespace blurr {

// A read-only private mapping of a whole file; unmapped when the last reference goes.
class MappedFile {
 public:
  static absl::StatusOr<std::shared_ptr<MappedFile>> Open(const std::string& path) {
    const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) {
      const int err = errno;
      if (err == ENOENT) return absl::NotFoundError(absl::StrCat(path, ": no such file"));
      return absl::FailedPreconditionError(absl::StrCat(path, ": cannot open: ", std::strerror(err)));
    }
    struct stat st;
    if (::fstat(fd, &st) != 0) {
      const int err = errno;
      ::close(fd);
      return absl::FailedPreconditionError(absl::StrCat(path, ": cannot stat: ", std::strerror(err)));
    }
    if (!S_ISREG(st.st_mode)) {
      ::close(fd);
      return absl::FailedPreconditionError(absl::StrCat(path, ": not a regular file"));
    }
    auto file = std::shared_ptr<MappedFile>(new MappedFile());
    file->size_ = static_cast<size_t>(st.st_size);
    if (file->size_ > 0) {
      void* p = ::mmap(nullptr, file->size_, PROT_READ, MAP_PRIVATE, fd, 0);
      if (p == MAP_FAILED) {
        const int err = errno;
        ::close(fd);
        return absl::ResourceExhaustedError(absl::StrCat(path, ": cannot mmap ", file->size_,
                                                         " bytes: ", std::strerror(err)));
      }
      file->data_ = static_cast<char*>(p);
    }
    ::close(fd);  // the mapping keeps the file alive
    return file;
  }

  ~MappedFile() {
    if (data_ != nullptr) ::munmap(data_, size_);
  }
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  char* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  MappedFile() = default;
  char* data_ = nullptr;
  size_t size_ = 0;
};

namespace {

using json = nlohmann::json;

// Element size of every dtype the safetensors format defines; nullopt for unknown names.
std::optional<size_t> SafetensorsDTypeSize(absl::string_view name) {
  static const auto* sizes = new absl::flat_hash_map<std::string, size_t>{
      {"F64", 8}, {"F32", 4},  {"F16", 2},  {"BF16", 2},    {"I64", 8},     {"I32", 4},
      {"I16", 2}, {"I8", 1},   {"U64", 8},  {"U32", 4},     {"U16", 2},     {"U8", 1},
      {"BOOL", 1}, {"F8_E4M3", 1}, {"F8_E5M2", 1}};
  auto it = sizes->find(name);
  if (it == sizes->end()) return std::nullopt;
  return it->second;
}

std::optional<DType> ReadableDType(absl::string_view name) {
  if (name == "F32") return DType::kF32;
  if (name == "BF16") return DType::kBF16;
  if (name == "F16") return DType::kF16;
  return std::nullopt;
}

absl::Status Corrupt(absl::string_view path, absl::string_view what) {
  return absl::DataLossError(absl::StrCat(path, ": invalid safetensors file: ", what));
}

// A non-negative JSON integer, or nullopt.
std::optional<uint64_t> JsonU64(const json& v) {
  if (v.is_number_unsigned()) return v.get<uint64_t>();
  if (v.is_number_integer() && v.get<int64_t>() >= 0) return static_cast<uint64_t>(v.get<int64_t>());
  return std::nullopt;
}

absl::StatusOr<SafetensorsEntry> ParseEntry(absl::string_view path, const std::string& name, const json& v) {
  auto bad = [&](absl::string_view what) { return Corrupt(path, absl::StrCat("tensor '", name, "': ", what)); };
  if (name.empty()) return Corrupt(path, "empty tensor name");
  if (!v.is_object()) return bad("entry is not a JSON object");
  SafetensorsEntry e;
  e.name = name;
  auto dt = v.find("dtype");
  if (dt == v.end() || !dt->is_string()) return bad("missing or non-string \"dtype\"");
  e.dtype_name = dt->get<std::string>();
  const std::optional<size_t> elem = SafetensorsDTypeSize(e.dtype_name);
  if (!elem) return bad(absl::StrCat("unknown dtype '", e.dtype_name, "'"));
  e.dtype = ReadableDType(e.dtype_name);

  auto sh = v.find("shape");
  if (sh == v.end() || !sh->is_array()) return bad("missing or non-array \"shape\"");
  // numel and byte size with overflow checks; every dim must fit int64 and the total too.
  uint64_t numel = 1;
  for (const json& d : *sh) {
    const std::optional<uint64_t> dim = JsonU64(d);
    if (!dim) return bad(absl::StrCat("shape ", sh->dump(), " has a dimension that is not a non-negative integer"));
    if (*dim > static_cast<uint64_t>(INT64_MAX) || __builtin_mul_overflow(numel, *dim, &numel) ||
        numel > static_cast<uint64_t>(INT64_MAX)) {
      return bad(absl::StrCat("shape ", sh->dump(), " overflows"));
    }
    e.shape.push_back(static_cast<int64_t>(*dim));
  }
  uint64_t nbytes = 0;
  if (__builtin_mul_overflow(numel, static_cast<uint64_t>(*elem), &nbytes)) {
    return bad(absl::StrCat("shape ", sh->dump(), " overflows"));
  }

  auto off = v.find("data_offsets");
  if (off == v.end() || !off->is_array() || off->size() != 2) {
    return bad("missing \"data_offsets\" or it is not a [begin, end] pair");
  }
  const std::optional<uint64_t> begin = JsonU64((*off)[0]);
  const std::optional<uint64_t> end = JsonU64((*off)[1]);
  if (!begin || !end) return bad(absl::StrCat("data_offsets ", off->dump(), " are not non-negative integers"));
  if (*begin > *end) return bad(absl::StrCat("data_offsets ", off->dump(), ": begin > end"));
  e.data_begin = *begin;
  e.data_end = *end;
  if (*end - *begin != nbytes) {
    return bad(absl::StrCat("data_offsets ", off->dump(), " span ", *end - *begin, " bytes but ", e.dtype_name,
                            ShapeToString(e.shape), " needs ", nbytes));
  }
  return e;
}

std::string RangeString(const SafetensorsEntry& e) {
  return absl::StrCat("'", e.name, "' [", e.data_begin, ", ", e.data_end, ")");
}

}  // namespace

SafetensorsFile::~SafetensorsFile() = default;

absl::string_view SafetensorsFile::header_json() const {
  return absl::string_view(mapping_->data() + 8, header_bytes_);
}

uint64_t SafetensorsFile::file_bytes() const { return mapping_->size(); }

absl::StatusOr<std::unique_ptr<SafetensorsFile>> SafetensorsFile::Open(const std::string& path) {
  BLURR_ASSIGN_OR_RETURN(std::shared_ptr<MappedFile> mapping, MappedFile::Open(path));
  const uint64_t size = mapping->size();
  if (size < 8) {
    return Corrupt(path, absl::StrCat("the file is ", size, " bytes, shorter than the 8-byte header length"));
  }
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | static_cast<unsigned char>(mapping->data()[i]);
  if (n > size - 8) {
    return Corrupt(path, absl::StrCat("header length ", n, " exceeds the ", size - 8,
                                      " bytes after the length field (truncated file?)"));
  }
  if (n > kSafetensorsMaxHeaderBytes) {
    return Corrupt(path, absl::StrCat("header length ", n, " exceeds the limit of ", kSafetensorsMaxHeaderBytes));
  }
  const char* header = mapping->data() + 8;
  if (n == 0 || header[0] != '{') return Corrupt(path, "the header is not a JSON object");

  // Parse with a callback that spots duplicate top-level keys (nlohmann keeps the last silently).
  absl::flat_hash_set<std::string> seen;
  std::string duplicate;
  json root;
  try {
    root = json::parse(
        header, header + n,
        [&](int depth, json::parse_event_t event, json& parsed) {
          if (depth == 1 && event == json::parse_event_t::key && duplicate.empty()) {
            const std::string& key = parsed.get_ref<const std::string&>();
            if (!seen.insert(key).second) duplicate = key;
          }
          return true;
        },
        /*allow_exceptions=*/true);
  } catch (const json::exception& e) {
    return Corrupt(path, absl::StrCat("bad header JSON: ", e.what()));
  }
  if (!root.is_object()) return Corrupt(path, "the header is not a JSON object");
  if (!duplicate.empty()) return Corrupt(path, absl::StrCat("tensor '", duplicate, "' appears twice in the header"));

  auto file = std::unique_ptr<SafetensorsFile>(new SafetensorsFile());
  file->path_ = path;
  file->header_bytes_ = n;
  const uint64_t data_bytes = size - 8 - n;
  try {
    for (auto it = root.begin(); it != root.end(); ++it) {
      if (it.key() == "__metadata__") {
        if (!it->is_object()) return Corrupt(path, "__metadata__ is not a JSON object");
        for (auto m = it->begin(); m != it->end(); ++m) {
          if (!m->is_string()) return Corrupt(path, absl::StrCat("__metadata__ value of '", m.key(), "' is not a string"));
          file->metadata_[m.key()] = m->get<std::string>();
        }
        continue;
      }
      BLURR_ASSIGN_OR_RETURN(SafetensorsEntry e, ParseEntry(path, it.key(), *it));
      file->entries_.push_back(std::move(e));
    }
  } catch (const json::exception& e) {
    return Corrupt(path, absl::StrCat("bad header: ", e.what()));
  }

  // The tensors must tile [0, data_bytes) exactly, as the reference reader requires.
  std::stable_sort(file->entries_.begin(), file->entries_.end(), [](const SafetensorsEntry& a, const SafetensorsEntry& b) {
    return a.data_begin != b.data_begin ? a.data_begin < b.data_begin : a.data_end < b.data_end;
  });
  uint64_t cursor = 0;
  const SafetensorsEntry* previous = nullptr;
  for (const SafetensorsEntry& e : file->entries_) {
    if (e.data_end > data_bytes) {
      return Corrupt(path, absl::StrCat("tensor ", RangeString(e), " lies beyond the ", data_bytes,
                                        "-byte data section"));
    }
    if (e.data_begin < cursor) {
      return Corrupt(path, absl::StrCat("tensors ", RangeString(*previous), " and ", RangeString(e), " overlap"));
    }
    if (e.data_begin > cursor) {
      return Corrupt(path, absl::StrCat("gap of ", e.data_begin - cursor, " unused bytes before tensor ",
                                        RangeString(e)));
    }
    cursor = e.data_end;
    previous = &e;
  }
  if (cursor != data_bytes) {
    return Corrupt(path, absl::StrCat("the tensors cover ", cursor, " bytes of a ", data_bytes,
                                      "-byte data section (trailing bytes)"));
  }
  for (size_t i = 0; i < file->entries_.size(); ++i) file->index_[file->entries_[i].name] = i;

  file->data_ = WrapStorage(mapping->data() + 8 + n, data_bytes, Device::Cpu(), mapping);
  file->mapping_ = std::move(mapping);
  return file;
}

const SafetensorsEntry* SafetensorsFile::Find(absl::string_view name) const {
  auto it = index_.find(name);
  return it == index_.end() ? nullptr : &entries_[it->second];
}

absl::StatusOr<Tensor> SafetensorsFile::Get(absl::string_view name) const {
  const SafetensorsEntry* e = Find(name);
  if (e == nullptr) return absl::NotFoundError(absl::StrCat(path_, ": no tensor '", name, "'"));
  if (!e->dtype) {
    return absl::InvalidArgumentError(absl::StrCat(path_, ": tensor '", e->name, "' has dtype ", e->dtype_name,
                                                   ", which is not supported (supported: F32, BF16, F16)"));
  }
  const size_t elem = DTypeSize(*e->dtype);
  const uintptr_t address = reinterpret_cast<uintptr_t>(data_->data()) + e->data_begin;
  if (address % elem == 0) return Tensor::FromStorage(data_, e->data_begin, *e->dtype, e->shape);
  // Misaligned (unpadded header): copy so that typed access is well defined.
  BLURR_ASSIGN_OR_RETURN(Tensor copy, Tensor::Host(*e->dtype, e->shape));
  std::memcpy(copy.raw(), static_cast<const char*>(data_->data()) + e->data_begin, copy.nbytes());
  return copy;
}

// --- SafetensorsSet ------------------------------------------------------------------------

absl::StatusOr<std::unique_ptr<SafetensorsSet>> SafetensorsSet::OpenDirectory(const std::string& dir) {
  std::error_code ec;
  const std::filesystem::path d(dir);
  const std::filesystem::path single = d / "model.safetensors";
  const std::filesystem::path index = d / "model.safetensors.index.json";
  if (std::filesystem::exists(single, ec)) return OpenFile(single.string());
  if (std::filesystem::exists(index, ec)) return OpenIndex(index.string());
  return absl::NotFoundError(
      absl::StrCat(dir, ": no model.safetensors or model.safetensors.index.json in the checkpoint directory"));
}

absl::StatusOr<std::unique_ptr<SafetensorsSet>> SafetensorsSet::OpenFile(const std::string& path) {
  BLURR_ASSIGN_OR_RETURN(std::unique_ptr<SafetensorsFile> file, SafetensorsFile::Open(path));
  auto set = std::unique_ptr<SafetensorsSet>(new SafetensorsSet());
  set->source_ = path;
  for (const SafetensorsEntry& e : file->entries()) set->where_[e.name] = 0;
  set->files_.push_back(std::move(file));
  return set;
}

absl::StatusOr<std::unique_ptr<SafetensorsSet>> SafetensorsSet::OpenIndex(const std::string& index_path) {
  BLURR_ASSIGN_OR_RETURN(const std::string text, loader_internal::ReadFileToString(index_path));
  auto bad = [&](absl::string_view what) {
    return absl::DataLossError(absl::StrCat(index_path, ": invalid safetensors index: ", what));
  };
  json root = json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (root.is_discarded()) return bad("not valid JSON");
  if (!root.is_object()) return bad("not a JSON object");
  auto wm = root.find("weight_map");
  if (wm == root.end() || !wm->is_object()) return bad("no \"weight_map\" object");

  // shard file name -> tensor names the index puts there.
  std::map<std::string, std::vector<std::string>> shards;
  for (auto it = wm->begin(); it != wm->end(); ++it) {
    if (!it->is_string()) return bad(absl::StrCat("weight_map entry '", it.key(), "' is not a string"));
    const std::string shard = it->get<std::string>();
    const std::filesystem::path p(shard);
    bool escapes = shard.empty() || p.is_absolute();
    for (const auto& part : p) escapes = escapes || part == "..";
    if (escapes) return bad(absl::StrCat("shard name '", shard, "' of tensor '", it.key(), "' is not a relative path inside the checkpoint"));
    shards[shard].push_back(it.key());
  }
  if (shards.empty()) return bad("\"weight_map\" is empty");

  auto set = std::unique_ptr<SafetensorsSet>(new SafetensorsSet());
  set->source_ = index_path;
  const std::filesystem::path base = std::filesystem::path(index_path).parent_path();
  for (const auto& [shard, names] : shards) {
    const std::string shard_path = (base / shard).string();
    auto file = SafetensorsFile::Open(shard_path);
    if (!file.ok()) {
      if (absl::IsNotFound(file.status())) {
        return absl::NotFoundError(absl::StrCat(index_path, ": shard '", shard, "' (holding '", names.front(),
                                                "' and ", names.size() - 1, " more) does not exist"));
      }
      return file.status();
    }
    const size_t position = set->files_.size();
    absl::flat_hash_set<absl::string_view> listed;
    for (const std::string& name : names) {
      if ((*file)->Find(name) == nullptr) {
        return absl::DataLossError(absl::StrCat(index_path, ": tensor '", name, "' is listed in shard '", shard,
                                                "' but that shard does not contain it"));
      }
      listed.insert(name);
      set->where_[name] = position;
    }
    for (const SafetensorsEntry& e : (*file)->entries()) {
      if (!listed.contains(e.name)) {
        return absl::DataLossError(absl::StrCat(index_path, ": shard '", shard, "' contains tensor '", e.name,
                                                "', which the index does not list for that shard"));
      }
    }
    set->files_.push_back(*std::move(file));
  }
  return set;
}

std::vector<std::string> SafetensorsSet::names() const {
  std::vector<std::string> out;
  out.reserve(where_.size());
  for (const auto& [name, file] : where_) out.push_back(name);
  std::sort(out.begin(), out.end());
  return out;
}

const SafetensorsFile* SafetensorsSet::FileOf(absl::string_view name) const {
  auto it = where_.find(name);
  return it == where_.end() ? nullptr : files_[it->second].get();
}

const SafetensorsEntry* SafetensorsSet::Find(absl::string_view name) const {
  const SafetensorsFile* f = FileOf(name);
  return f == nullptr ? nullptr : f->Find(name);
}

absl::StatusOr<Tensor> SafetensorsSet::Get(absl::string_view name) const {
  const SafetensorsFile* f = FileOf(name);
  if (f == nullptr) return absl::NotFoundError(absl::StrCat(source_, ": no tensor '", name, "'"));
  return f->Get(name);
}

// --- Writer --------------------------------------------------------------------------------

absl::string_view SafetensorsDTypeName(DType dtype) {
  switch (dtype) {
    case DType::kF32: return "F32";
    case DType::kBF16: return "BF16";
    case DType::kF16: return "F16";
    case DType::kI32: return "I32";
    case DType::kU8: return "U8";
  }
  return "?";
}

namespace {

class FileSink final : public SafetensorsSink {
 public:
  FileSink(std::FILE* f, const std::string& path) : f_(f), path_(path) {}
  absl::Status Append(const void* data, size_t bytes) override {
    if (bytes == 0) return absl::OkStatus();
    if (std::fwrite(data, 1, bytes, f_) != bytes) {
      return absl::DataLossError(absl::StrCat(path_, ": write failed: ", std::strerror(errno)));
    }
    written_ += bytes;
    return absl::OkStatus();
  }
  uint64_t written() const { return written_; }

 private:
  std::FILE* f_;
  const std::string& path_;
  uint64_t written_ = 0;
};

}  // namespace

absl::Status WriteSafetensorsStreaming(
    const std::string& path, absl::Span<const SafetensorsTensorInfo> tensors, const SafetensorsMetadata& metadata,
    absl::FunctionRef<absl::Status(size_t index, SafetensorsSink& sink)> produce) {
  // Header.
  nlohmann::ordered_json header = nlohmann::ordered_json::object();
  if (!metadata.empty()) {
    nlohmann::ordered_json meta = nlohmann::ordered_json::object();
    for (const auto& [k, v] : metadata) meta[k] = v;
    header["__metadata__"] = std::move(meta);
  }
  // Data order: decreasing element size (stable), so every tensor is aligned to its element size.
  std::vector<size_t> order(tensors.size());
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) {
    return DTypeSize(tensors[a].dtype) > DTypeSize(tensors[b].dtype);
  });
  std::vector<uint64_t> sizes(tensors.size());
  std::vector<uint64_t> offsets(tensors.size());
  absl::flat_hash_set<absl::string_view> names;
  for (size_t i = 0; i < tensors.size(); ++i) {
    const SafetensorsTensorInfo& t = tensors[i];
    if (t.name.empty() || t.name == "__metadata__") {
      return absl::InvalidArgumentError(absl::StrCat("cannot write a tensor named '", t.name, "'"));
    }
    if (!names.insert(t.name).second) {
      return absl::InvalidArgumentError(absl::StrCat("tensor '", t.name, "' given twice"));
    }
    uint64_t numel = 1;
    for (int64_t d : t.shape) {
      if (d < 0 || __builtin_mul_overflow(numel, static_cast<uint64_t>(d), &numel)) {
        return absl::InvalidArgumentError(absl::StrCat("tensor '", t.name, "' has a bad shape ", ShapeToString(t.shape)));
      }
    }
    sizes[i] = numel * DTypeSize(t.dtype);
  }
  uint64_t offset = 0;
  for (size_t i : order) {
    offsets[i] = offset;
    offset += sizes[i];
  }
  // Header entries in the caller's order.
  for (size_t i = 0; i < tensors.size(); ++i) {
    const SafetensorsTensorInfo& t = tensors[i];
    nlohmann::ordered_json entry;
    entry["dtype"] = std::string(SafetensorsDTypeName(t.dtype));
    entry["shape"] = nlohmann::ordered_json::array();
    for (int64_t d : t.shape) entry["shape"].push_back(d);
    entry["data_offsets"] = {offsets[i], offsets[i] + sizes[i]};
    header[t.name] = std::move(entry);
  }
  std::string text = header.dump();
  text.append((8 - text.size() % 8) % 8, ' ');
  unsigned char length[8];
  for (int i = 0; i < 8; ++i) length[i] = static_cast<unsigned char>(static_cast<uint64_t>(text.size()) >> (8 * i));

  const std::string tmp = path + ".tmp";
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  if (f == nullptr) {
    return absl::FailedPreconditionError(absl::StrCat(tmp, ": cannot create: ", std::strerror(errno)));
  }
  std::setvbuf(f, nullptr, _IOFBF, 1 << 20);
  FileSink sink(f, tmp);
  auto write_all = [&]() -> absl::Status {
    BLURR_RETURN_IF_ERROR(sink.Append(length, 8));
    BLURR_RETURN_IF_ERROR(sink.Append(text.data(), text.size()));
    for (size_t i : order) {
      const uint64_t before = sink.written();
      BLURR_RETURN_IF_ERROR(produce(i, sink));
      const uint64_t got = sink.written() - before;
      if (got != sizes[i]) {
        return absl::InternalError(absl::StrCat("producer wrote ", got, " bytes for tensor '", tensors[i].name,
                                                "', expected ", sizes[i]));
      }
    }
    if (std::fflush(f) != 0) return absl::DataLossError(absl::StrCat(tmp, ": write failed: ", std::strerror(errno)));
    return absl::OkStatus();
  };
  absl::Status status = write_all();
  if (std::fclose(f) != 0 && status.ok()) {
    status = absl::DataLossError(absl::StrCat(tmp, ": close failed: ", std::strerror(errno)));
  }
  if (status.ok() && std::rename(tmp.c_str(), path.c_str()) != 0) {
    status = absl::FailedPreconditionError(absl::StrCat("cannot rename ", tmp, " to ", path, ": ", std::strerror(errno)));
  }
  if (!status.ok()) std::remove(tmp.c_str());
  return status;
}

absl::Status WriteSafetensors(const std::string& path, absl::Span<const std::pair<std::string, Tensor>> tensors,
                              const SafetensorsMetadata& metadata) {
  std::vector<SafetensorsTensorInfo> infos;
  infos.reserve(tensors.size());
  for (const auto& [name, t] : tensors) {
    if (!t.defined()) return absl::InvalidArgumentError(absl::StrCat("tensor '", name, "' is undefined"));
    if (!t.device().is_cpu()) {
      return absl::InvalidArgumentError(absl::StrCat("tensor '", name, "' is on ", t.device().ToString(),
                                                     "; only host tensors can be written"));
    }
    infos.push_back({name, t.dtype(), t.shape()});
  }
  return WriteSafetensorsStreaming(path, infos, metadata, [&](size_t i, SafetensorsSink& sink) {
    return sink.Append(tensors[i].second.raw(), tensors[i].second.nbytes());
  });
}

}  // namespace blurr
