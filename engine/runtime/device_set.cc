#include "engine/runtime/device_set.h"

#include <dlfcn.h>

#include <algorithm>
#include <optional>
#include <utility>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

constexpr char kExpected[] = "expected cpu, cpu:K, cuda, cuda:N or cuda:all, comma-separated";
constexpr int kMaxDeviceIndex = 1023;

// "K" of "cpu:K" / "cuda:N": decimal digits only, at most kMaxDeviceIndex.
std::optional<int> ParseIndex(absl::string_view digits) {
  int index = -1;
  const bool all_digits = !digits.empty() && digits.size() <= 4 &&
                          std::all_of(digits.begin(), digits.end(), [](char c) { return c >= '0' && c <= '9'; });
  if (!all_digits || !absl::SimpleAtoi(digits, &index) || index > kMaxDeviceIndex) return std::nullopt;
  return index;
}

// One element that is not cuda:all.
std::optional<DeviceSpec> ParseElement(absl::string_view element) {
  if (element == "cpu") return DeviceSpec{Device::Cpu(), "cpu:0"};
  if (element == "cuda") return DeviceSpec{Device::Cuda(0), "cuda:0"};
  if (absl::ConsumePrefix(&element, "cpu:")) {
    const std::optional<int> k = ParseIndex(element);
    if (!k) return std::nullopt;
    return DeviceSpec{Device::Cpu(), absl::StrCat("cpu:", *k)};
  }
  if (absl::ConsumePrefix(&element, "cuda:")) {
    const std::optional<int> n = ParseIndex(element);
    if (!n) return std::nullopt;
    return DeviceSpec{Device::Cuda(*n), absl::StrCat("cuda:", *n)};
  }
  return std::nullopt;
}

}  // namespace

absl::StatusOr<std::vector<DeviceSpec>> ParseDeviceList(absl::string_view text,
                                                        const std::function<absl::StatusOr<int>()>& cuda_device_count) {
  const std::vector<absl::string_view> elements = absl::StrSplit(text, ',');
  if (elements.size() == 1 && absl::StripAsciiWhitespace(elements[0]).empty()) {
    return absl::InvalidArgumentError(absl::StrCat("no device given; ", kExpected));
  }
  std::vector<DeviceSpec> devices;
  absl::flat_hash_map<std::string, size_t> position;  // name -> element number (1-based)
  for (size_t i = 0; i < elements.size(); ++i) {
    const absl::string_view element = absl::StripAsciiWhitespace(elements[i]);
    const size_t number = i + 1;
    if (element.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat("element ", number, " of '", text, "' is empty; separate devices by single commas"));
    }
    if (element == "cuda:all") {
      if (elements.size() != 1) {
        return absl::InvalidArgumentError(absl::StrCat(
            "'cuda:all' (element ", number, ") means every CUDA device and cannot be listed with other devices"));
      }
      BLURR_ASSIGN_OR_RETURN(const int count, cuda_device_count());
      if (count < 1) return absl::UnavailableError("cuda:all: no CUDA device is visible to this process");
      for (int n = 0; n < count; ++n) devices.push_back(DeviceSpec{Device::Cuda(n), absl::StrCat("cuda:", n)});
      return devices;
    }
    std::optional<DeviceSpec> spec = ParseElement(element);
    if (!spec) {
      return absl::InvalidArgumentError(
          absl::StrCat("'", element, "' (element ", number, ") is not a device; ", kExpected));
    }
    if (auto it = position.find(spec->name); it != position.end()) {
      const std::string alias = element == spec->name ? "" : absl::StrCat(", that is ", spec->name);
      return absl::InvalidArgumentError(absl::StrCat("'", element, "' (element ", number, alias,
                                                     ") is already listed as element ", it->second,
                                                     "; list each device once"));
    }
    if (!devices.empty() && devices.front().device.type != spec->device.type) {
      return absl::InvalidArgumentError(absl::StrCat("'", element, "' (element ", number, ") is not of the kind of '",
                                                     devices.front().name,
                                                     "' (element 1); list CPU engines or CUDA devices, not both"));
    }
    position.emplace(spec->name, number);
    devices.push_back(*std::move(spec));
  }
  return devices;
}

absl::StatusOr<int> CudaDeviceCount() {
  // The two driver entry points needed, by their C signatures (CUresult is an int enum; 0 = success).
  using CuInit = int (*)(unsigned int flags);
  using CuDeviceGetCount = int (*)(int* count);
  void* driver = dlopen("libcuda.so.1", RTLD_NOW | RTLD_LOCAL);  // never closed: backends use it later
  if (driver == nullptr) {
    const char* why = dlerror();
    return absl::UnavailableError(absl::StrCat("cannot count CUDA devices: no CUDA driver (",
                                               why != nullptr ? why : "libcuda.so.1 not found", ")"));
  }
  auto init = reinterpret_cast<CuInit>(dlsym(driver, "cuInit"));
  auto get_count = reinterpret_cast<CuDeviceGetCount>(dlsym(driver, "cuDeviceGetCount"));
  if (init == nullptr || get_count == nullptr) {
    return absl::UnavailableError("cannot count CUDA devices: libcuda.so.1 lacks cuInit / cuDeviceGetCount");
  }
  constexpr int kCudaErrorNoDevice = 100;  // CUDA_ERROR_NO_DEVICE
  if (const int r = init(0); r != 0) {
    if (r == kCudaErrorNoDevice) return 0;
    return absl::UnavailableError(absl::StrCat("cannot count CUDA devices: cuInit failed (CUresult ", r, ")"));
  }
  int count = 0;
  if (const int r = get_count(&count); r != 0) {
    return absl::UnavailableError(
        absl::StrCat("cannot count CUDA devices: cuDeviceGetCount failed (CUresult ", r, ")"));
  }
  return count;
}

int LeastLoadedDevice(absl::Span<const DeviceLoad> loads) {
  int best = -1;
  for (int d = 0; d < static_cast<int>(loads.size()); ++d) {
    // Strictly less on (work, bytes): equal loads keep the lower index.
    if (best < 0 || std::make_pair(loads[d].queued_work, loads[d].episode_bytes) <
                        std::make_pair(loads[best].queued_work, loads[best].episode_bytes)) {
      best = d;
    }
  }
  return best;
}

DeviceSet::DeviceSet(std::vector<Member> members, EpisodeStore* store) : members_(std::move(members)), store_(store) {
  BLURR_CHECK(!members_.empty()) << "a DeviceSet needs at least one device";
  BLURR_CHECK(store_ != nullptr && store_->devices() == size())
      << "the episode store must have one pool per device (" << size() << ")";
  for (const Member& m : members_) BLURR_CHECK(m.scheduler != nullptr) << m.name << " has no scheduler";
}

std::vector<DeviceLoad> DeviceSet::Loads() const {
  const std::vector<EpisodeStoreStats> pools = store_->DeviceStats();
  std::vector<DeviceLoad> loads;
  loads.reserve(members_.size());
  for (int d = 0; d < size(); ++d) {
    loads.push_back(DeviceLoad{members_[d].scheduler->load().work(), pools[d].cache_bytes});
  }
  return loads;
}

int DeviceSet::Place(absl::string_view id) const {
  if (std::optional<int> live = store_->DeviceOf(id)) return *live;
  return LeastLoadedDevice(Loads());
}

absl::StatusOr<int> DeviceSet::PlaceAndSubmit(absl::string_view id,
                                              const std::function<EngineTask(int device)>& make_task) {
  absl::MutexLock lock(&placement_mu_);
  const int device = Place(id);
  BLURR_RETURN_IF_ERROR(members_[device].scheduler->SubmitTask(make_task(device)));
  return device;
}

absl::Status DeviceSet::SubmitAct(ActJob job) {
  const int device = job.episode->device;
  return members_[device].scheduler->SubmitAct(std::move(job));
}

absl::Status DeviceSet::SubmitActs(std::vector<ActJob>& jobs) {
  std::vector<std::vector<size_t>> by_device(members_.size());
  for (size_t i = 0; i < jobs.size(); ++i) by_device[jobs[i].episode->device].push_back(i);
  // Every device's place first (in device order), then the groups: a refusal anywhere gives the
  // places already held back and leaves every job with the caller.
  for (int d = 0; d < size(); ++d) {
    if (by_device[d].empty()) continue;
    if (absl::Status s = members_[d].scheduler->Reserve(); !s.ok()) {
      for (int r = 0; r < d; ++r) {
        if (!by_device[r].empty()) members_[r].scheduler->Unreserve();
      }
      return s;
    }
  }
  for (int d = 0; d < size(); ++d) {
    if (by_device[d].empty()) continue;
    std::vector<ActJob> group;
    group.reserve(by_device[d].size());
    for (size_t i : by_device[d]) group.push_back(std::move(jobs[i]));
    members_[d].scheduler->SubmitReserved(group);
  }
  return absl::OkStatus();
}

absl::Status DeviceSet::End(absl::string_view id, std::function<void(std::shared_ptr<StoredEpisode>)> on_worker) {
  BLURR_ASSIGN_OR_RETURN(std::shared_ptr<StoredEpisode> ended, store_->End(id));
  const int device = ended->device;
  // Shared with the task, so the episode and the callback survive a refused submission.
  auto episode = std::make_shared<std::shared_ptr<StoredEpisode>>(std::move(ended));
  auto fn = std::make_shared<std::function<void(std::shared_ptr<StoredEpisode>)>>(std::move(on_worker));
  EngineTask task;
  task.run = [episode, fn](absl::Status) { (*fn)(std::move(*episode)); };
  if (!members_[device].scheduler->SubmitTask(std::move(task), QueueLimit::kBypass).ok()) (*fn)(std::move(*episode));
  return absl::OkStatus();
}

void DeviceSet::Release(std::vector<std::shared_ptr<StoredEpisode>> episodes, std::function<void(int device)> after) {
  std::vector<std::vector<std::shared_ptr<StoredEpisode>>> by_device(members_.size());
  for (std::shared_ptr<StoredEpisode>& e : episodes) by_device[e->device].push_back(std::move(e));
  for (int d = 0; d < size(); ++d) {
    if (by_device[d].empty()) continue;
    EngineTask task;
    task.run = [d, after, dropped = std::move(by_device[d])](absl::Status) mutable {
      dropped.clear();
      if (after) after(d);
    };
    // Refused only while the scheduler stops; the episodes are then dropped with the task, here.
    (void)members_[d].scheduler->SubmitTask(std::move(task), QueueLimit::kBypass);
  }
}

}  // namespace blurr
