// EpisodeStore: the server's episodes by ID (design.md section 5), byte-budgeted, with LRU eviction
// and an idle TTL. Thread-safe.
//
//   * IDs are at most 128 printable ASCII characters (0x20..0x7E); an empty ID asks the store for
//     a generated one ("ep-" + 16 hex digits).
//   * Each episode lives on one device (an index into `device_names`; one device when that is
//     empty) and is charged EpisodeFootprintBytes() (its device caches plus its host state)
//     against that device's pool of `cache_limit_bytes`; every episode counts against the store's
//     `max_episodes`. Inserting beyond a limit evicts least-recently-used episodes that no Act is
//     using: first from the episode's own device until its pool has room, then from any device
//     until the count does. When only busy episodes are left, or the episode alone is larger than
//     a pool, Insert fails with RESOURCE_EXHAUSTED.
//   * An episode idle for longer than `idle_ttl` is evicted by EvictIdle() (the server calls it
//     periodically). Busy episodes are never evicted.
//   * Ended, evicted and replaced IDs are remembered for `tombstone_ttl` (at most
//     `max_tombstones` of them), so a later lookup fails with NOT_FOUND saying which:
//     "episode X was evicted (reason)", "episode X ended", or "unknown episode X".
//   * Handles are shared_ptr: an episode that an in-flight Act holds outlives its removal. Two
//     Acts of one episode serialize on StoredEpisode::mu.
//   * The store never destroys an episode itself while holding a handle elsewhere: removal
//     functions hand the removed handles back, so the caller chooses the thread that drops them
//     (device memory is freed on the engine's worker thread).
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <functional>
#include <list>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "engine/runtime/engine.h"

namespace blurr {

constexpr size_t kEpisodeIdMaxLength = 128;

// Why an episode left the store.
enum class EpisodeRemoval : uint8_t {
  kEnded,     // EndEpisode
  kReplaced,  // StartEpisode with the same ID
  kLru,       // evicted to make room (max_episodes or the byte budget)
  kIdleTtl,   // evicted after idle_ttl without an Act
};
// "ended", "replaced", "lru", "idle_ttl" (the metric label values of evictions).
absl::string_view EpisodeRemovalName(EpisodeRemoval reason);

// What the store charges for an episode: its device caches (Episode::cache_bytes) plus its host
// state (instruction, token ids, embeddings' host copies, the last chunk of `chunk_values` floats).
size_t EpisodeFootprintBytes(const Episode& episode, size_t chunk_values);

// One stored episode. The const fields never change after insertion (readable without `mu`).
struct StoredEpisode {
  StoredEpisode(std::string id, std::unique_ptr<Episode> episode, size_t bytes, absl::Time created, int device = 0)
      : id(std::move(id)),
        bytes(bytes),
        device(device),
        created(created),
        options(episode->model.options),
        signature(options.ToString()),
        episode(std::move(episode)) {}

  const std::string id;
  const size_t bytes;
  const int device;  // the device whose engine built it and runs its Acts (and whose pool it is charged to)
  const absl::Time created;
  const InferenceOptions options;  // the resolved options the episode executes
  const std::string signature;     // options.ToString(): the batch key of its Acts
  // Held for the whole of an Act: Acts of one episode run one at a time, in order.
  absl::Mutex mu;
  std::unique_ptr<Episode> episode ABSL_GUARDED_BY(mu);
  // Acts queued or running on this episode (see EpisodeLease); busy episodes are not evicted.
  std::atomic<int> in_use{0};
};

// Marks an episode busy for as long as it lives (one queued or running Act).
class EpisodeLease {
 public:
  EpisodeLease() = default;
  explicit EpisodeLease(std::shared_ptr<StoredEpisode> episode) : episode_(std::move(episode)) {
    if (episode_) episode_->in_use.fetch_add(1, std::memory_order_relaxed);
  }
  EpisodeLease(EpisodeLease&& other) noexcept : episode_(std::move(other.episode_)) {}
  EpisodeLease& operator=(EpisodeLease&& other) noexcept {
    if (this != &other) {
      Release();
      episode_ = std::move(other.episode_);
    }
    return *this;
  }
  EpisodeLease(const EpisodeLease&) = delete;
  EpisodeLease& operator=(const EpisodeLease&) = delete;
  ~EpisodeLease() { Release(); }

  StoredEpisode* get() const { return episode_.get(); }
  StoredEpisode* operator->() const { return episode_.get(); }
  const std::shared_ptr<StoredEpisode>& shared() const { return episode_; }

 private:
  void Release() {
    if (episode_) episode_->in_use.fetch_sub(1, std::memory_order_relaxed);
    episode_.reset();
  }
  std::shared_ptr<StoredEpisode> episode_;
};

struct EpisodeStoreOptions {
  int max_episodes = 1024;                     // in the whole store
  size_t cache_limit_bytes = size_t{4} << 30;  // of each device's pool
  // One pool per device ("cuda:0", "cuda:1"), named in messages; empty: one unnamed pool.
  std::vector<std::string> device_names;
  absl::Duration idle_ttl = absl::Minutes(10);   // InfiniteDuration: never
  absl::Duration tombstone_ttl = absl::Hours(1);  // how long removed IDs are remembered
  size_t max_tombstones = 16384;
  // Called (outside the store's lock) once per episode that leaves the store, with the reason.
  std::function<void(EpisodeRemoval)> on_removal;
  // The clock (tests inject one).
  std::function<absl::Time()> now = [] { return absl::Now(); };
};

struct EpisodeStoreStats {
  int episodes = 0;
  size_t cache_bytes = 0;
};

class EpisodeStore {
 public:
  explicit EpisodeStore(EpisodeStoreOptions options);
  EpisodeStore(const EpisodeStore&) = delete;
  EpisodeStore& operator=(const EpisodeStore&) = delete;

  const EpisodeStoreOptions& options() const { return options_; }

  // INVALID_ARGUMENT (saying what to fix) unless `id` is 1..128 printable ASCII characters.
  static absl::Status ValidateId(absl::string_view id);
  // A fresh ID not currently in the store.
  std::string GenerateId();

  struct InsertResult {
    std::shared_ptr<StoredEpisode> episode;
    bool replaced = false;
    // Episodes that left the store (the replaced one, LRU victims): drop them where device
    // memory may be freed.
    std::vector<std::shared_ptr<StoredEpisode>> removed;
  };
  // Inserts `episode` under `id` (already valid) on `device`, replacing an episode with the same
  // ID (whichever device holds it). RESOURCE_EXHAUSTED when it cannot fit (see the header
  // comment); `episode` is then dropped. INVALID_ARGUMENT for a device the store has no pool for.
  absl::StatusOr<InsertResult> Insert(const std::string& id, std::unique_ptr<Episode> episode, size_t bytes,
                                      int device = 0);

  // The episode, marked most recently used; NOT_FOUND with the reason otherwise.
  absl::StatusOr<std::shared_ptr<StoredEpisode>> Find(absl::string_view id);
  // The device of the episode stored under `id`, without marking it used; nullopt when none is.
  std::optional<int> DeviceOf(absl::string_view id) const;
  // Marks the episode used now (after an Act) if it is still the one stored under its ID.
  void Touch(const StoredEpisode& episode);
  // Removes the episode (EndEpisode); NOT_FOUND as Find.
  absl::StatusOr<std::shared_ptr<StoredEpisode>> End(absl::string_view id);
  // Evicts every episode idle for longer than idle_ttl and not in use.
  std::vector<std::shared_ptr<StoredEpisode>> EvictIdle();
  // Removes everything (shutdown).
  std::vector<std::shared_ptr<StoredEpisode>> Clear();

  // Pools: max(1, device_names.size()).
  int devices() const { return devices_; }
  // The whole store, and each device's pool (index = device).
  EpisodeStoreStats stats() const;
  std::vector<EpisodeStoreStats> DeviceStats() const;

 private:
  struct Entry {
    std::shared_ptr<StoredEpisode> episode;
    absl::Time last_used;
    std::list<std::string>::iterator lru_pos;  // position in lru_ (front = most recent)
  };
  struct Tombstone {
    EpisodeRemoval reason;
    absl::Time when;
  };

  // Removes `id` (present) and records its tombstone; appends the handle to `removed`.
  void RemoveLocked(const std::string& id, EpisodeRemoval reason, absl::Time now,
                    std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>>* removed)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  void AddTombstoneLocked(const std::string& id, EpisodeRemoval reason, absl::Time now)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  absl::Status NotFoundLocked(absl::string_view id, absl::Time now) ABSL_SHARED_LOCKS_REQUIRED(mu_);
  void Notify(const std::vector<std::pair<std::shared_ptr<StoredEpisode>, EpisodeRemoval>>& removed) const;

  const EpisodeStoreOptions options_;
  const int devices_;
  mutable absl::Mutex mu_;
  absl::flat_hash_map<std::string, Entry> episodes_ ABSL_GUARDED_BY(mu_);
  std::list<std::string> lru_ ABSL_GUARDED_BY(mu_);
  size_t bytes_ ABSL_GUARDED_BY(mu_) = 0;
  // Per device: bytes charged and episodes stored (devices_ entries each).
  std::vector<size_t> device_bytes_ ABSL_GUARDED_BY(mu_);
  std::vector<int> device_episodes_ ABSL_GUARDED_BY(mu_);
  absl::flat_hash_map<std::string, Tombstone> tombstones_ ABSL_GUARDED_BY(mu_);
  std::deque<std::pair<std::string, absl::Time>> tombstone_order_ ABSL_GUARDED_BY(mu_);  // oldest first
  std::mt19937_64 id_rng_ ABSL_GUARDED_BY(mu_);
};

}  // namespace blurr
