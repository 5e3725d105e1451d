// A fixed pool of worker threads for decoding, FOV alignment and postprocessing. Submit never
// blocks; the scheduler's admission limits bound how much work can be queued.
#ifndef SM4DEPTH_SERVER_THREAD_POOL_H_
#define SM4DEPTH_SERVER_THREAD_POOL_H_

#include <algorithm>
#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

namespace sm4depth::server {

class ThreadPool {
 public:
  // Throws std::system_error when a thread cannot start, after joining those that did (a
  // joinable std::thread destroyed by the unwinding would call std::terminate).
  explicit ThreadPool(int threads) {
    try {
      for (int i = 0; i < std::max(1, threads); ++i) workers_.emplace_back([this] { Loop(); });
    } catch (...) {
      Stop();
      throw;
    }
  }
  ~ThreadPool() { Stop(); }
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  void Submit(std::function<void()> task) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      tasks_.push_back(std::move(task));
    }
    cv_.notify_one();
  }

  // Runs what is queued, then joins the workers.
  void Stop() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (stopping_) return;
      stopping_ = true;
    }
    cv_.notify_all();
    for (auto& t : workers_) t.join();
  }

 private:
  void Loop() {
    while (true) {
      std::function<void()> task;
      {
        std::unique_lock<std::mutex> lock(mu_);
        cv_.wait(lock, [&] { return stopping_ || !tasks_.empty(); });
        if (tasks_.empty()) return;
        task = std::move(tasks_.front());
        tasks_.pop_front();
      }
      task();
    }
  }

  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> tasks_;
  bool stopping_ = false;
  std::vector<std::thread> workers_;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_THREAD_POOL_H_
