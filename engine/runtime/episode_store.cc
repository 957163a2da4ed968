#include "engine/runtime/episode_store.h"

#include <algorithm>
#include <cstdio>

#include "absl/container/flat_hash_set.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace blurr {
namespace {

std::string DescribeRemoval(EpisodeRemoval reason, const EpisodeStoreOptions& options) {
  switch (reason) {
    case EpisodeRemoval::kEnded: return "ended";
    case EpisodeRemoval::kReplaced: return "replaced";
    case EpisodeRemoval::kLru:
      return absl::StrCat("least recently used, to make room: the server keeps at most ", options.max_episodes,
                          " episodes and ", options.cache_limit_bytes, " bytes of episode caches",
                          options.device_names.size() > 1 ? " per device" : "");
    case EpisodeRemoval::kIdleTtl:
      return absl::StrCat("idle for longer than the episode TTL of ", absl::FormatDuration(options.idle_ttl));
  }
  return "?";
}

// Printable form of an ID for messages (IDs in messages are already validated, but Find may see
// anything a client sent).
std::string Quote(absl::string_view id) {
  std::string out = "'";
  for (char ch : id.substr(0, kEpisodeIdMaxLength)) {
    const unsigned char c = static_cast<unsigned char>(ch);
    if (c >= 0x20 && c <= 0x7E) {
      out.push_back(ch);
    } else {
      absl::StrAppend(&out, absl::StrFormat("\\x%02x", c));
    }
  }
  if (id.size() > kEpisodeIdMaxLength) out += "...";
  out += "'";
  return out;
}

}  // namespace

absl::string_view EpisodeRemovalName(EpisodeRemoval reason) {
  switch (reason) {
    case EpisodeRemoval::kEnded: return "ended";
    case EpisodeRemoval::kReplaced: return "replaced";
    case EpisodeRemoval::kLru: return "lru";
    case EpisodeRemoval::kIdleTtl: return "idle_ttl";
  }
  return "?";
}

size_t EpisodeFootprintBytes(const Episode& episode, size_t chunk_values) {
  size_t host = sizeof(Episode) + episode.instruction.capacity() + episode.prompt.ids.capacity() * sizeof(int32_t) +
                episode.prompt.mask.capacity() + episode.model.token_ids.capacity() * sizeof(int32_t) +
                episode.model.token_mask.capacity() + episode.model.times.capacity() * sizeof(float);
  host += std::max(episode.last_chunk.capacity(), chunk_values) * sizeof(float);
  return episode.cache_bytes() + host;
}

EpisodeStore::EpisodeStore(EpisodeStoreOptions options)
    : options_(std::move(options)),
      devices_(std::max<int>(1, static_cast<int>(options_.device_names.size()))),
      device_bytes_(devices_, 0),
      device_episodes_(devices_, 0),
      id_rng_(std::random_device{}()) {}

absl::Status EpisodeStore::ValidateId(absl::string_view id) {
  if (id.empty()) return absl::InvalidArgumentError("episode_id is empty: set it to the ID StartEpisode returned");
  if (id.size() > kEpisodeIdMaxLength) {
    return absl::InvalidArgumentError(absl::StrCat("episode_id has ", id.size(), " characters; use at most ",
                                                   kEpisodeIdMaxLength, " printable ASCII characters"));
  }
  for (size_t i = 0; i < id.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(id[i]);
    if (c < 0x20 || c > 0x7E) {
      return absl::InvalidArgumentError(
          absl::StrFormat("episode_id has a non-printable or non-ASCII byte 0x%02x at position %d; use only "
                          "printable ASCII characters (0x20..0x7E)",
                          c, i));
    }
  }
  return absl::OkStatus();
}

std::string EpisodeStore::GenerateId() {
  absl::MutexLock lock(&mu_);
  while (true) {
    std::string id = absl::StrFormat("ep-%016x", id_rng_());
    if (!episodes_.contains(id) && !tombstones_.contains(id)) return id;
  }
}

absl::StatusOr<EpisodeStore::InsertResult> EpisodeStore::Insert(const std::string& id,
                                                                std::unique_ptr<Episode> episode, size_t bytes,
                                                                int device) {
  if (device < 0 || device >= devices_) {
    return absl::InvalidArgumentError(
        absl::StrCat("EpisodeStore::Insert: device ", device, " out of range (", devices_, " device pools)"));
  }
  // " on cuda:1" in messages when there are several pools.
  const std::string on_device =
      options_.device_names.size() > 1 ? absl::StrCat(" on ", options_.device_names[device]) : "";
  if (bytes > options_.cache_limit_bytes) {
    return absl::ResourceExhaustedError(absl::StrCat("the episode needs ", bytes,
                                                     " bytes of cache, more than the server's whole episode cache "
                                                     "limit of ",
                                                     options_.cache_limit_bytes, " bytes", on_device));
  }
  std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>> removed;
  InsertResult result;
  {
    absl::MutexLock lock(&mu_);
    const absl::Time now = options_.now();
    size_t count = episodes_.size();
    size_t used = device_bytes_[device];
    if (auto it = episodes_.find(id); it != episodes_.end()) {
      count -= 1;
      if (it->second.episode->device == device) used -= it->second.episode->bytes;
    }
    auto count_fits = [&] { return count + 1 <= static_cast<size_t>(options_.max_episodes); };
    auto bytes_fit = [&] { return used + bytes <= options_.cache_limit_bytes; };
    // Pick LRU victims (oldest first, skipping busy ones and the one being replaced): from this
    // device until its pool has room, then from any device until the count fits.
    std::vector<std::string> victims;
    absl::flat_hash_set<std::string> chosen;
    auto pick = [&](std::optional<int> only_device, const std::function<bool()>& fits) {
      for (auto it = lru_.rbegin(); it != lru_.rend() && !fits(); ++it) {
        if (*it == id || chosen.contains(*it)) continue;
        const Entry& e = episodes_.at(*it);
        if (only_device.has_value() && e.episode->device != *only_device) continue;
        if (e.episode->in_use.load(std::memory_order_relaxed) > 0) continue;
        victims.push_back(*it);
        chosen.insert(*it);
        count -= 1;
        if (e.episode->device == device) used -= e.episode->bytes;
      }
    };
    pick(device, bytes_fit);
    pick(std::nullopt, count_fits);
    if (!count_fits() || !bytes_fit()) {
      return absl::ResourceExhaustedError(
          absl::StrCat("the episode pool", on_device, " is full (", episodes_.size(), " episodes, ",
                       device_bytes_[device], " of ", options_.cache_limit_bytes, " cache bytes, limit ",
                       options_.max_episodes,
                       " episodes) and every episode is in use; end finished episodes with EndEpisode or retry "
                       "later"));
    }
    for (const std::string& v : victims) RemoveLocked(v, EpisodeRemoval::kLru, now, &removed);
    if (episodes_.contains(id)) {
      RemoveLocked(id, EpisodeRemoval::kReplaced, now, &removed);
      result.replaced = true;
    }
    tombstones_.erase(id);  // the ID is live again (its stale order entry expires by itself)
    auto stored = std::make_shared<StoredEpisode>(id, std::move(episode), bytes, now, device);
    lru_.push_front(id);
    episodes_.emplace(id, Entry{stored, now, lru_.begin()});
    bytes_ += bytes;
    device_bytes_[device] += bytes;
    device_episodes_[device] += 1;
    result.episode = std::move(stored);
  }
  Notify(removed);
  for (auto& [e, reason] : removed) result.removed.push_back(std::move(e));
  return result;
}

absl::StatusOr<std::shared_ptr<StoredEpisode>> EpisodeStore::Find(absl::string_view id) {
  absl::MutexLock lock(&mu_);
  const absl::Time now = options_.now();
  auto it = episodes_.find(id);
  if (it == episodes_.end()) return NotFoundLocked(id, now);
  Entry& e = it->second;
  e.last_used = now;
  lru_.splice(lru_.begin(), lru_, e.lru_pos);
  return e.episode;
}

std::optional<int> EpisodeStore::DeviceOf(absl::string_view id) const {
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(id);
  if (it == episodes_.end()) return std::nullopt;
  return it->second.episode->device;
}

void EpisodeStore::Touch(const StoredEpisode& episode) {
  absl::MutexLock lock(&mu_);
  auto it = episodes_.find(episode.id);
  if (it == episodes_.end() || it->second.episode.get() != &episode) return;
  it->second.last_used = options_.now();
  lru_.splice(lru_.begin(), lru_, it->second.lru_pos);
}

absl::StatusOr<std::shared_ptr<StoredEpisode>> EpisodeStore::End(absl::string_view id) {
  std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>> removed;
  {
    absl::MutexLock lock(&mu_);
    const absl::Time now = options_.now();
    auto it = episodes_.find(id);
    if (it == episodes_.end()) return NotFoundLocked(id, now);
    RemoveLocked(it->first, EpisodeRemoval::kEnded, now, &removed);
  }
  Notify(removed);
  return std::move(removed.front().first);
}

std::vector<std::shared_ptr<StoredEpisode>> EpisodeStore::EvictIdle() {
  std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>> removed;
  {
    absl::MutexLock lock(&mu_);
    const absl::Time now = options_.now();
    // Expire old tombstones too (entries refreshed since are left to their newer order entry).
    while (!tombstone_order_.empty() && now - tombstone_order_.front().second > options_.tombstone_ttl) {
      auto it = tombstones_.find(tombstone_order_.front().first);
      if (it != tombstones_.end() && it->second.when == tombstone_order_.front().second) tombstones_.erase(it);
      tombstone_order_.pop_front();
    }
    if (options_.idle_ttl != absl::InfiniteDuration()) {
      std::vector<std::string> victims;
      for (auto it = lru_.rbegin(); it != lru_.rend(); ++it) {
        const Entry& e = episodes_.at(*it);
        if (now - e.last_used <= options_.idle_ttl) break;  // the rest were used more recently
        if (e.episode->in_use.load(std::memory_order_relaxed) > 0) continue;
        victims.push_back(*it);
      }
      for (const std::string& v : victims) RemoveLocked(v, EpisodeRemoval::kIdleTtl, now, &removed);
    }
  }
  Notify(removed);
  std::vector<std::shared_ptr<StoredEpisode>> out;
  for (auto& [e, reason] : removed) out.push_back(std::move(e));
  return out;
}

std::vector<std::shared_ptr<StoredEpisode>> EpisodeStore::Clear() {
  absl::MutexLock lock(&mu_);
  std::vector<std::shared_ptr<StoredEpisode>> out;
  for (auto& [id, e] : episodes_) out.push_back(std::move(e.episode));
  episodes_.clear();
  lru_.clear();
  bytes_ = 0;
  std::fill(device_bytes_.begin(), device_bytes_.end(), 0);
  std::fill(device_episodes_.begin(), device_episodes_.end(), 0);
  return out;
}

EpisodeStoreStats EpisodeStore::stats() const {
  absl::MutexLock lock(&mu_);
  return EpisodeStoreStats{static_cast<int>(episodes_.size()), bytes_};
}

std::vector<EpisodeStoreStats> EpisodeStore::DeviceStats() const {
  absl::MutexLock lock(&mu_);
  std::vector<EpisodeStoreStats> out;
  out.reserve(devices_);
  for (int d = 0; d < devices_; ++d) out.push_back(EpisodeStoreStats{device_episodes_[d], device_bytes_[d]});
  return out;
}

void EpisodeStore::RemoveLocked(const std::string& id, EpisodeRemoval reason, absl::Time now,
                                std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>>* removed) {
  auto it = episodes_.find(id);
  Entry entry = std::move(it->second);
  episodes_.erase(it);
  lru_.erase(entry.lru_pos);
  bytes_ -= entry.episode->bytes;
  device_bytes_[entry.episode->device] -= entry.episode->bytes;
  device_episodes_[entry.episode->device] -= 1;
  if (reason != EpisodeRemoval::kReplaced) AddTombstoneLocked(entry.episode->id, reason, now);
  removed->emplace_back(std::move(entry.episode), reason);
}

void EpisodeStore::AddTombstoneLocked(const std::string& id, EpisodeRemoval reason, absl::Time now) {
  if (options_.max_tombstones == 0) return;
  tombstones_[id] = Tombstone{reason, now};
  tombstone_order_.emplace_back(id, now);
  while (tombstones_.size() > options_.max_tombstones && !tombstone_order_.empty()) {
    auto it = tombstones_.find(tombstone_order_.front().first);
    if (it != tombstones_.end() && it->second.when == tombstone_order_.front().second) tombstones_.erase(it);
    tombstone_order_.pop_front();
  }
  // Stale order entries (IDs re-tombstoned later) are bounded too.
  while (tombstone_order_.size() > 2 * options_.max_tombstones) {
    auto it = tombstones_.find(tombstone_order_.front().first);
    if (it != tombstones_.end() && it->second.when == tombstone_order_.front().second) tombstones_.erase(it);
    tombstone_order_.pop_front();
  }
}

absl::Status EpisodeStore::NotFoundLocked(absl::string_view id, absl::Time now) {
  auto it = tombstones_.find(id);
  if (it != tombstones_.end() && now - it->second.when <= options_.tombstone_ttl) {
    if (it->second.reason == EpisodeRemoval::kEnded) {
      return absl::NotFoundError(
          absl::StrCat("episode ", Quote(id), " ended; call StartEpisode to start a new one"));
    }
    return absl::NotFoundError(absl::StrCat("episode ", Quote(id), " was evicted (",
                                            DescribeRemoval(it->second.reason, options_),
                                            "); call StartEpisode again to continue"));
  }
  return absl::NotFoundError(
      absl::StrCat("unknown episode ", Quote(id), "; call StartEpisode first and use the episode_id it returns"));
}

void EpisodeStore::Notify(const std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>>& removed) const {
  if (!options_.on_removal) return;
  for (const auto& [e, reason] : removed) options_.on_removal(reason);
}

}  // namespace blurr
