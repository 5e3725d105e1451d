// Soak: streams open, send, cancel and close at random against an in-process server for a
// while, with oversized, corrupt and truncated frames among good ones, while the process's
// memory is sampled. It fails when memory that is not given back grows after the warm-up by
// more than the threshold (the heap's bytes in use, or resident memory outside the heap: see
// Run), when any frame is answered out of order, twice, or with the wrong status, or when
// frame and stream states are not all released at the end. It is linked with the server's heap
// allocator (jemalloc, include/sm4depth/process_allocator.h): the memory it measures is the
// server's. TRAP: on glibc's one untrimmed arena the heap's high-water mark stepped up by 10-60
// MiB at a time under this load while the bytes in use stayed flat, and the fitted growth of
// the resident size ranged from 3.6 to 103 MiB over runs of the same code.
//   soak [--seconds 120] [--clients 4] [--threshold-mib 24] [--seed N]
//   soak --leak-bytes-per-frame 1048576 --expect-leak ...    the positive control: a deliberate
//        leak at the decode point (the fault-injection build's hook), that many bytes from the
//        heap and as many pages outside it per frame, must be caught by both checks.
// CTest runs both (soak, soak_positive_control); docs/SECURITY.md gives the longer run.
#include <grpcpp/grpcpp.h>
#include <malloc.h>
#include <sys/mman.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <map>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "fault_injection.h"
#include "service_test_support.h"
#include "sm4depth/process_allocator.h"

namespace sm4depth::testing {
namespace {

using Clock = std::chrono::steady_clock;

int64_t ResidentBytes() {
  std::ifstream status("/proc/self/status");
  std::string line;
  while (std::getline(status, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::atoll(line.c_str() + 6) * 1024;
  }
  return 0;
}

constexpr double kMiB = 1 << 20;

// One second's sample: the kernel's resident size and the allocator's own view.
struct Sample {
  double t = 0;          // seconds since the clients started
  double resident = 0;   // VmRSS
  double heap_held = 0;  // the pages the allocator holds (its metadata included)
  double heap_used = 0;  // the bytes in use by the program
  double cached = 0;     // of those, the model's input buffers held for reuse (InputPool)
};

Sample TakeSample(double t, const server::ServiceMetrics& metrics) {
  Sample s;
  s.t = t;
  // Read before the heap, so that a buffer given back in between is left in the count.
  if (metrics.input_buffers) s.cached = metrics.input_buffers().cached_bytes;
  s.resident = static_cast<double>(ResidentBytes());
  const HeapState heap = ProcessHeapState();
  if (heap.jemalloc) {
    s.heap_held = static_cast<double>(heap.resident_bytes);
    s.heap_used = static_cast<double>(heap.allocated_bytes);
  } else {
    const struct mallinfo2 mi = mallinfo2();
    s.heap_held = static_cast<double>(mi.arena + mi.hblkhd);
    s.heap_used = static_cast<double>(mi.uordblks + mi.hblkhd);
  }
  return s;
}

struct Growth {
  double first = 0, last = 0;  // the first and last windows' floors, bytes
  double mib = 0;              // the fitted growth over the span after the warm-up
};

// The floor of a series (the minimum of each of six windows after the first quarter), fitted
// by least squares, times the span. A floor, not the samples: a batch's workspace comes and
// goes by about 100 MiB (seen here: 817 <-> 923 MiB within seconds, the floor flat), and a fit
// through those spikes reported 48 MiB of "growth" on a run that leaked nothing. A leak raises
// the floor with it.
template <typename Of>
Growth FloorGrowth(const std::vector<Sample>& samples, Of of) {
  const size_t n = samples.size();
  const size_t warm = n / 4;
  constexpr size_t kWindows = 6;
  std::vector<std::pair<double, double>> floors;  // (window's mid time, its minimum)
  const size_t per = (n - warm) / kWindows;
  for (size_t w = 0; per > 0 && w < kWindows; ++w) {
    const size_t from = warm + w * per, to = w + 1 == kWindows ? n : from + per;
    double lo = 1e300;
    for (size_t i = from; i < to; ++i) lo = std::min(lo, of(samples[i]));
    floors.emplace_back(0.5 * (samples[from].t + samples[to - 1].t), lo);
  }
  double sx = 0, sy = 0, sxx = 0, sxy = 0;
  for (const auto& [x, y] : floors) {
    sx += x;
    sy += y;
    sxx += x * x;
    sxy += x * y;
  }
  const double m = static_cast<double>(floors.size());
  const double denom = m * sxx - sx * sx;
  const double slope = m >= 2 && denom > 0 ? (m * sxy - sx * sy) / denom : 0;  // bytes per s
  const double span = n > warm ? samples[n - 1].t - samples[warm].t : 0;
  Growth g;
  g.mib = slope * span / kMiB;
  if (!floors.empty()) {
    g.first = floors.front().second;
    g.last = floors.back().second;
  }
  return g;
}

enum class Kind { kGood, kOversized, kCorrupt, kTruncated };

struct Frame {
  v1::DepthRequest request;
  int expected_code;
};

// A PNG whose header says 20000 x 20000: over the pixel limit, refused before decoding.
std::string OversizedPngHeader() {
  std::string png = EncodePng(SyntheticImage(64, 48, 1));
  auto put32 = [&](size_t at, uint32_t v) {
    for (int i = 0; i < 4; ++i) png[at + i] = static_cast<char>((v >> (24 - 8 * i)) & 0xff);
  };
  put32(16, 20000);  // IHDR width
  put32(20, 20000);  // IHDR height
  return png;
}

Frame MakeFrame(Kind kind, uint64_t id, std::mt19937& rng) {
  const int w = 64 + 32 * static_cast<int>(rng() % 8);
  const int h = 48 + 24 * static_cast<int>(rng() % 8);
  Frame f{GoodRequest(id, SyntheticImage(w, h, static_cast<int>(rng() % 1000))), 0};
  switch (kind) {
    case Kind::kGood:
      if (rng() % 2 == 0) f.request.set_encoded(EncodeJpeg(SyntheticImage(w, h, static_cast<int>(id))));
      break;
    case Kind::kOversized:
      f.request.set_encoded(OversizedPngHeader());
      f.expected_code = static_cast<int>(grpc::StatusCode::RESOURCE_EXHAUSTED);
      break;
    case Kind::kCorrupt: {
      std::string bytes(200 + rng() % 2000, '\0');
      for (char& c : bytes) c = static_cast<char>(rng());
      f.request.set_encoded(bytes);
      f.expected_code = static_cast<int>(grpc::StatusCode::INVALID_ARGUMENT);
      break;
    }
    case Kind::kTruncated: {
      std::string jpeg = EncodeJpeg(SyntheticImage(w, h, 3));
      f.request.set_encoded(jpeg.substr(0, jpeg.size() / 2));
      f.expected_code = static_cast<int>(grpc::StatusCode::INVALID_ARGUMENT);
      break;
    }
  }
  return f;
}

struct Totals {
  std::atomic<int64_t> streams{0}, cancelled_streams{0}, frames{0}, answered{0}, errors{0};
  std::mutex mu;
  std::vector<std::string> problems;
  void Problem(const std::string& p) {
    std::lock_guard<std::mutex> lock(mu);
    if (problems.size() < 20) problems.push_back(p);
    errors.fetch_add(1);
  }
};

// One stream: 1..8 frames of random kinds; a quarter of the streams are cancelled midway.
void OneStream(v1::DepthService::Stub* stub, std::mt19937& rng, Totals* totals) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
  auto stream = stub->StreamDepth(&ctx);
  const int n = 1 + static_cast<int>(rng() % 8);
  const bool cancel = rng() % 4 == 0;
  const int cancel_after = static_cast<int>(rng() % n);
  std::vector<int> expected;
  totals->streams.fetch_add(1);
  for (int i = 0; i < n; ++i) {
    const unsigned r = rng() % 10;
    const Kind kind = r < 7 ? Kind::kGood : r == 7 ? Kind::kOversized : r == 8 ? Kind::kCorrupt
                                                                              : Kind::kTruncated;
    Frame f = MakeFrame(kind, static_cast<uint64_t>(i + 1), rng);
    if (cancel && i == cancel_after) break;
    if (!stream->Write(f.request)) break;
    expected.push_back(f.expected_code);
    totals->frames.fetch_add(1);
  }
  if (cancel) {
    // Sometimes after reading an answer, sometimes at once: frames at every stage are cut.
    v1::DepthResponse first;
    if (rng() % 2 == 0 && !expected.empty()) stream->Read(&first);
    ctx.TryCancel();
    totals->cancelled_streams.fetch_add(1);
    v1::DepthResponse r;
    while (stream->Read(&r)) {
    }
    stream->Finish();
    return;
  }
  stream->WritesDone();
  v1::DepthResponse r;
  size_t got = 0;
  while (stream->Read(&r)) {
    if (got >= expected.size()) {
      totals->Problem("an answer more than frames sent");
      break;
    }
    if (r.frame_id() != got + 1) {
      totals->Problem("frame " + std::to_string(r.frame_id()) + " answered where " +
                      std::to_string(got + 1) + " was due");
    }
    if (r.status().code() != expected[got]) {
      totals->Problem("frame " + std::to_string(got + 1) + ": status " +
                      std::to_string(r.status().code()) + " (" + r.status().message() +
                      "), expected " + std::to_string(expected[got]));
    }
    ++got;
    totals->answered.fetch_add(1);
  }
  grpc::Status st = stream->Finish();
  if (!st.ok()) totals->Problem("stream ended " + st.error_message());
  if (got != expected.size()) {
    totals->Problem(std::to_string(expected.size() - got) + " frames of a stream unanswered");
  }
}

int Run(int argc, char** argv) {
  double seconds = 120;
  int clients = 4;
  double threshold_mib = 24;
  int64_t leak_bytes = 0;
  bool expect_leak = false;
  unsigned seed = 1;
  bool verbose = false;  // every sample: seconds, resident MiB, frames answered so far
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "soak: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--seconds") seconds = std::atof(next());
    else if (a == "--clients") clients = std::atoi(next());
    else if (a == "--threshold-mib") threshold_mib = std::atof(next());
    else if (a == "--leak-bytes-per-frame") leak_bytes = std::atoll(next());
    else if (a == "--expect-leak") expect_leak = true;
    else if (a == "--seed") seed = static_cast<unsigned>(std::atoi(next()));
    else if (a == "--verbose") verbose = true;
    else {
      std::fprintf(stderr, "soak: unknown argument %s\n", a.c_str());
      return 2;
    }
  }
  if (!(seconds >= 10) || clients < 1) {
    std::fprintf(stderr, "soak: --seconds >= 10 and --clients >= 1\n");
    return 2;
  }
  if (leak_bytes > 0) {
    // The positive control: every decoded frame leaks, touched so that it is resident.
    // TRAP: a malloc whose block is only memset and dropped may be removed by the compiler
    // (allocation elision): the first control "leaked" nothing. The blocks are kept in a list
    // that is never freed, so they stay allocated and resident.
    static std::mutex leak_mu;
    static auto* leaked = new std::vector<char*>();
    // Both kinds the soak judges: a block from the heap (malloc) and pages outside it (mmap),
    // each of the given size, so that the control shows each check bites.
    server::fault::SetHook([leak_bytes](server::fault::Point p, uint64_t) {
      if (p != server::fault::Point::kDecode) return;
      const size_t bytes = static_cast<size_t>(leak_bytes);
      char* leak = static_cast<char*>(std::malloc(bytes));
      std::memset(leak, 1, bytes);
      void* pages = mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
      if (pages != MAP_FAILED) std::memset(pages, 1, bytes);
      std::lock_guard<std::mutex> lock(leak_mu);
      leaked->push_back(leak);
      if (pages != MAP_FAILED) leaked->push_back(static_cast<char*>(pages));
    });
  }
  server::ServerOptions o = TestServerOptions();
  o.max_frame_pixels = 4'000'000;
  o.max_batch_size = 4;
  o.max_queue_delay_us = 5000;
  // The server's allocator (jemalloc, process_allocator.h): say which one was measured.
  std::printf("soak: heap: %s\n", ProcessHeapState().description.c_str());
  auto server = server::DepthServer::Start(o);
  if (!server.ok() || !(*server)->WaitUntilServing(std::chrono::seconds(120)).ok()) {
    std::fprintf(stderr, "soak: the server did not start\n");
    return 1;
  }
  auto channel = Channel((*server)->port());
  Totals totals;
  const auto start = Clock::now();
  const auto end = start + std::chrono::duration_cast<Clock::duration>(
                               std::chrono::duration<double>(seconds));
  std::vector<std::thread> workers;
  for (int c = 0; c < clients; ++c) {
    workers.emplace_back([&, c] {
      std::mt19937 rng(seed * 7919 + static_cast<unsigned>(c));
      auto stub = v1::DepthService::NewStub(channel);
      while (Clock::now() < end) OneStream(stub.get(), rng, &totals);
    });
  }
  // Four samples a second; the first quarter is the warm-up (allocator pools, OpenCV, gRPC).
  // A window's floor is its lowest sample, the moment fewest frames were out: the more samples,
  // the nearer it comes to the memory at rest (once a second, the floors of 30 s windows of a
  // run that leaked nothing wandered 132-143 MiB).
  std::vector<Sample> samples;
  while (Clock::now() < end) {
    std::this_thread::sleep_for(std::chrono::milliseconds(250));
    samples.push_back(TakeSample(std::chrono::duration<double>(Clock::now() - start).count(),
                                 (*server)->metrics()));
    if (verbose && samples.size() % 4 == 0) {
      const Sample& s = samples.back();
      std::printf("soak: %.0f s %.1f MiB %lld answered; heap %.1f MiB, %.1f MiB in use (%.1f MiB "
                  "input buffers held for reuse)\n",
                  s.t, s.resident / kMiB, static_cast<long long>(totals.answered.load()),
                  s.heap_held / kMiB, s.heap_used / kMiB, s.cached / kMiB);
      std::fflush(stdout);
    }
  }
  for (auto& w : workers) w.join();
  const bool released = WaitFor([&] { return NothingLeaked(**server); }, std::chrono::seconds(20));
  (*server)->Shutdown();

  // What is measured: memory the process does not give back. Two parts, each the fitted
  // growth of its floor after the warm-up (FloorGrowth), each under the threshold:
  //  - the heap's bytes in use (the allocator's own count): a leak through malloc or new
  //    raises it, and nothing else does;
  //  - resident memory outside the heap (resident size minus the pages the allocator holds):
  //    thread stacks, mmap, anything not allocated through malloc.
  // TRAP: the resident size itself is not the measure. The allocator keeps freed pages
  // (process_allocator.h), so the heap it holds is the high-water mark of the bytes in use
  // plus fragmentation: it steps up by 5-7 MiB whenever four clients' frames happen to peak
  // together (seen: in use 155 -> 289 MiB for a second, the heap 467 -> 474 MiB for good), and
  // a 120 s CI run failed at 25.5 MiB of resident growth while the bytes in use stayed flat.
  // Those steps are reported (the heap held) but are not a leak; the long run in
  // docs/SECURITY.md is where the heap is seen to level off.
  // TRAP: the model's input pool keeps up to 16 buffers given back (2.9 MiB each here) for
  // reuse, and it keeps one more whenever more frames than ever before are out beside the
  // input ring at once: a high-water mark that the bytes in use rise with, one buffer at a
  // time, for minutes (jeprof: InputPool::Acquire 54 -> 57 MiB between two points of one run;
  // a CI run failed at 25.2 MiB: floor 142.8 -> 163.3). Bounded by the pool (input_path_test),
  // it is not a leak, so what is judged is the bytes in use less those held for reuse. A buffer
  // that is never given back is not in the pool, and still counted.
  const Growth used =
      FloorGrowth(samples, [](const Sample& s) { return s.heap_used - s.cached; });
  const Growth cached = FloorGrowth(samples, [](const Sample& s) { return s.cached; });
  const Growth outside =
      FloorGrowth(samples, [](const Sample& s) { return s.resident - s.heap_held; });
  const Growth held = FloorGrowth(samples, [](const Sample& s) { return s.heap_held; });
  const Growth resident = FloorGrowth(samples, [](const Sample& s) { return s.resident; });
  std::printf(
      "soak: %.0f s, %d clients: %lld streams (%lld cancelled), %lld frames sent, %lld "
      "answered%s\n",
      seconds, clients, static_cast<long long>(totals.streams.load()),
      static_cast<long long>(totals.cancelled_streams.load()),
      static_cast<long long>(totals.frames.load()), static_cast<long long>(totals.answered.load()),
      leak_bytes > 0 ? ", with a deliberate leak" : "");
  auto report = [&](const char* what, const Growth& g, bool judged) {
    std::printf("soak: %s: floor %.1f MiB after warm-up, %.1f MiB at the end, fitted growth "
                "%.1f MiB%s\n",
                what, g.first / kMiB, g.last / kMiB, g.mib,
                judged ? (g.mib > threshold_mib ? " (OVER the threshold)" : " (under the threshold)")
                       : " (reported, not judged)");
  };
  std::printf("soak: threshold %.1f MiB\n", threshold_mib);
  report("heap in use, less input buffers held for reuse", used, true);
  report("input buffers held for reuse", cached, false);
  report("resident outside the heap", outside, true);
  report("heap held (high-water mark and fragmentation)", held, false);
  report("resident size", resident, false);
  for (const std::string& p : totals.problems) std::printf("soak: PROBLEM: %s\n", p.c_str());
  if (!released) std::printf("soak: PROBLEM: frame or stream states not all released\n");
  const bool grew = used.mib > threshold_mib || outside.mib > threshold_mib;
  if (expect_leak) {
    // The control leaks both kinds: each check must catch its own.
    const bool caught = used.mib > threshold_mib && outside.mib > threshold_mib;
    std::printf("soak: positive control: the leak was %s (in the heap: %s, outside it: %s)\n",
                caught ? "caught" : "NOT caught", used.mib > threshold_mib ? "caught" : "NOT caught",
                outside.mib > threshold_mib ? "caught" : "NOT caught");
    return caught ? 0 : 1;
  }
  const bool ok = !grew && totals.errors.load() == 0 && released && totals.answered.load() > 0;
  std::printf("soak: %s\n", ok ? "PASSED" : "FAILED");
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace sm4depth::testing

int main(int argc, char** argv) { return sm4depth::testing::Run(argc, argv); }
