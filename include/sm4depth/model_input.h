// The network's input for one frame, written once. FOV alignment samples the received image
// straight into a buffer from an InputPool (AlignImageToInput, fov_alignment.h), and
// DepthModel::Predict runs a batch of one on that memory as it is: between the image's bytes
// and the network there is that one pass and no copy. Buffers go back to their pool and are
// reused, so a steady stream allocates no frame-sized input memory. Frames that take
// consecutive sequence numbers (AcquireInSequence) get neighbouring buffers of one ring, so a
// batch of them is one tensor as it lies: no gathering copy for batches either. No LibTorch.
#ifndef SM4DEPTH_MODEL_INPUT_H_
#define SM4DEPTH_MODEL_INPUT_H_

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

namespace sm4depth {

// 3 planes (R, G, B) of height x width floats, ImageNet-normalised, the layout NormalizeToChw
// (depth_model.h) writes. Copies share the buffer; it goes back to its pool when the last copy
// goes. What the memory holds is the writer's business: Acquire does not clear it.
class InputBuffer {
 public:
  InputBuffer() = default;
  bool empty() const { return block_ == nullptr; }
  float* data() const;
  int width() const;
  int height() const;
  size_t size() const;  // floats: 3 x height x width
  struct Block;

 private:
  friend class InputPool;
  std::shared_ptr<Block> block_;
};

// Thread-safe. Up to `keep` buffers given back are held for reuse; more are freed.
class InputPool {
 public:
  // Memory for one buffer of `bytes` (64-byte aligned), and the object that owns it (freed
  // when the buffer is). The default takes it from the heap; a CUDA model gives page-locked
  // host memory, so that the copy to the device is one asynchronous DMA.
  struct Memory {
    float* data = nullptr;
    std::shared_ptr<void> owner;
  };
  using Allocator = std::function<Memory(size_t bytes)>;

  InputPool(int width, int height, Allocator allocator = nullptr, int keep = 16);
  ~InputPool();
  InputPool(const InputPool&) = delete;
  InputPool& operator=(const InputPool&) = delete;

  InputBuffer Acquire();
  // A ring of `slots` buffers side by side in one allocation (made at its first use; 0, the
  // default, means none). A batch of frames whose sequence numbers follow one another, without
  // passing the ring's end, then lies as one [batch, 3, h, w] block (Adjacent).
  void UseRing(int slots);
  int ring_slots() const;
  // The ring's buffer sequence % slots when it is free; otherwise (a frame of that slot is
  // still out) or without a ring, a buffer as Acquire gives. Never blocks.
  InputBuffer AcquireInSequence(uint64_t sequence);
  // Whether the buffers lie one after the other in memory, in this order (one or none: true).
  static bool Adjacent(const std::vector<InputBuffer>& buffers);
  int width() const { return width_; }
  int height() const { return height_; }
  // Buffers allocated so far (an acquire that reused a buffer does not count; a ring counts
  // once): for tests and for the metrics of a steady state.
  int64_t allocations() const;
  // AcquireInSequence calls that found their ring slot still out (and took another buffer).
  int64_t ring_misses() const;
  // Bytes of the buffers given back and held for reuse (at most `keep` of them): memory the
  // pool keeps that no frame uses. It rises to the most buffers out beside the ring at once.
  size_t cached_bytes() const;

 private:
  struct State;
  // Hands the block out; it comes back to GiveBack when the buffer's last copy goes.
  InputBuffer Lend(std::unique_ptr<InputBuffer::Block> block);
  int width_, height_;
  Allocator allocator_;
  std::shared_ptr<State> state_;  // buffers still out keep it alive after the pool goes
};

}  // namespace sm4depth

#endif  // SM4DEPTH_MODEL_INPUT_H_
