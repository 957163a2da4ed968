// Helpers shared by the runtime tests.
#pragma once

#include <memory>
#include <utility>

#include <gtest/gtest.h>

#include "absl/synchronization/notification.h"
#include "engine/runtime/scheduler.h"

namespace blurr::testing_util {

// Parks the scheduler's worker on a task until the returned notification is notified, so work
// piles up in the queue behind it. Returns once the worker is inside the task.
inline std::shared_ptr<absl::Notification> BlockWorker(Scheduler& s) {
  auto release = std::make_shared<absl::Notification>();
  auto started = std::make_shared<absl::Notification>();
  EngineTask task;
  task.run = [release, started](absl::Status) {
    started->Notify();
    release->WaitForNotification();
  };
  EXPECT_TRUE(s.SubmitTask(std::move(task), QueueLimit::kBypass).ok());
  started->WaitForNotification();
  return release;
}

}  // namespace blurr::testing_util
