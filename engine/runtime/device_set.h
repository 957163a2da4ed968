// Several devices of one host (design.md section 11): one Engine and one Scheduler per device, one
// episode store with a byte-budgeted pool per device, and the rule that places each new episode.
//
// Device names. Every device has a name that is also its `device` metric label and its
// GetServerInfo name: "cuda:N" for a GPU, "cpu:K" for a CPU engine. ParseDeviceList reads the
// server's --device value:
//   cpu | cpu:K            one CPU engine (named cpu:0, or cpu:K)
//   cuda | cuda:N          one GPU (cuda = cuda:0)
//   cuda:all               every visible CUDA device (CUDA_VISIBLE_DEVICES applies), in index order
//   A,B,...                several of the above, e.g. cuda:0,cuda:1 or cpu:0,cpu:1,cpu:2
// A list holds devices of one kind only (all CPU or all CUDA: episodes must resolve their options
// alike wherever they land), each at most once; cuda:all stands alone. Several CPU engines share
// the host's cores: they exist so that placement and routing run (and are tested) without a GPU.
//
// Placement. A new episode goes to the least-loaded device:
//   1. the least queued work: the scheduler's queue depth plus the items its worker is running
//      (Scheduler::load().work()), so a device busy with Acts or StartEpisodes is avoided;
//   2. among equals, the fewest bytes charged to the device's episode pool (the device whose
//      episodes' caches take the least memory: on an idle server, episodes spread evenly);
//   3. among equals, the lowest device index (the first in the --device list).
// An episode then stays on its device for its whole life: its caches live there and every later
// Act, BatchAct item, StreamAct message and EndEpisode for it runs on that device's scheduler.
// StartEpisode with the ID of a live episode replaces it on the same device (stickiness: a
// client that changes the instruction mid-episode keeps its device).
#pragma once

#include <cstddef>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/synchronization/mutex.h"
#include "absl/types/span.h"
#include "engine/core/tensor.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/episode_store.h"
#include "engine/runtime/scheduler.h"

namespace blurr {

// One device of a --device list.
struct DeviceSpec {
  Device device;     // what the engine's backend runs on (Device::Cpu() for every CPU engine)
  std::string name;  // "cuda:1", "cpu:0"
};

// Parses a --device value (see the header comment). Errors are INVALID_ARGUMENT naming the bad
// element; cuda:all asks `cuda_device_count` and passes its error on.
absl::StatusOr<std::vector<DeviceSpec>> ParseDeviceList(absl::string_view text,
                                                        const std::function<absl::StatusOr<int>()>& cuda_device_count);

// The number of CUDA devices this process can use, from the CUDA driver (libcuda.so.1, opened with
// dlopen like the CUDA backend module, so nothing links the CUDA libraries). UNAVAILABLE without a
// driver or when it cannot initialise.
absl::StatusOr<int> CudaDeviceCount();

// How busy a device is, as placement sees it.
struct DeviceLoad {
  int queued_work = 0;       // Scheduler::load().work()
  size_t episode_bytes = 0;  // bytes charged to the device's episode pool
};

// The index of the least-loaded device by the placement rule above; -1 when `loads` is empty.
int LeastLoadedDevice(absl::Span<const DeviceLoad> loads);

class DeviceSet {
 public:
  struct Member {
    std::string name;                // DeviceSpec::name
    Engine* engine = nullptr;        // not owned
    Scheduler* scheduler = nullptr;  // not owned; runs this device's engine work
  };

  // `members` in device order (index = StoredEpisode::device), at least one; `store` has one pool
  // per member (EpisodeStoreOptions::device_names). Neither is owned; both outlive the set.
  DeviceSet(std::vector<Member> members, EpisodeStore* store);
  DeviceSet(const DeviceSet&) = delete;
  DeviceSet& operator=(const DeviceSet&) = delete;

  int size() const { return static_cast<int>(members_.size()); }
  const Member& member(int device) const { return members_[device]; }
  EpisodeStore& store() const { return *store_; }

  // Every device's load now, in device order.
  std::vector<DeviceLoad> Loads() const;
  // Where a StartEpisode for `id` runs: the device of the live episode with that ID, else the
  // least-loaded device.
  int Place(absl::string_view id) const;
  // Places a StartEpisode for `id` (as Place) and queues `make_task(device)` on that device's
  // scheduler, one placement at a time: the next placement sees this one's task in the loads, so
  // a burst of StartEpisodes spreads over the devices instead of piling onto the one that looked
  // idle to all of them. Returns the device, or the scheduler's refusal.
  absl::StatusOr<int> PlaceAndSubmit(absl::string_view id, const std::function<EngineTask(int device)>& make_task);

  // Queues an Act on the scheduler of its episode's device (`job.episode` must be set); the
  // scheduler's errors (RESOURCE_EXHAUSTED when that device's queue is full, UNAVAILABLE).
  absl::Status SubmitAct(ActJob job);
  // Queues the Acts of one call (BatchAct) on their devices, each device's share side by side, all
  // of them or none: the call is admitted when every device it touches would admit one more item
  // (Scheduler::Reserve), so a lock-step step never runs in part. On success the jobs are moved
  // from; on error (the first refusing device's: RESOURCE_EXHAUSTED naming it, UNAVAILABLE) none
  // is queued and all are left in `jobs` as they were (their `done` not called).
  absl::Status SubmitActs(std::vector<ActJob>& jobs);
  // Removes the episode from the store (NOT_FOUND as EpisodeStore::End) and runs `on_worker` with
  // it on its device's worker, after the Acts already queued there (inline, on this thread, when
  // that scheduler has stopped).
  absl::Status End(absl::string_view id, std::function<void(std::shared_ptr<StoredEpisode>)> on_worker);
  // Drops `episodes` on their devices' workers (device memory is freed there), then runs
  // `after(device)` on each of those workers. Episodes of a stopped scheduler are dropped here.
  void Release(std::vector<std::shared_ptr<StoredEpisode>> episodes, std::function<void(int device)> after = {});

 private:
  const std::vector<Member> members_;
  EpisodeStore* const store_;
  absl::Mutex placement_mu_;  // serializes PlaceAndSubmit
};

}  // namespace blurr
