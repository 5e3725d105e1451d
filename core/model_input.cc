#include "sm4depth/model_input.h"

#include <algorithm>
#include <cstdlib>
#include <mutex>
#include <new>
#include <utility>
#include <vector>

namespace sm4depth {

// Buffers side by side in one allocation; a slot is out from AcquireInSequence until its
// buffer's last copy goes.
struct Ring {
  InputPool::Memory memory;
  std::vector<bool> out;  // under State::mu
};

struct InputBuffer::Block {
  InputPool::Memory memory;
  int width = 0, height = 0;
  std::shared_ptr<Ring> ring;  // a ring's slot (memory is a view into it), or null
  int slot = -1;
};

float* InputBuffer::data() const { return block_ ? block_->memory.data : nullptr; }
int InputBuffer::width() const { return block_ ? block_->width : 0; }
int InputBuffer::height() const { return block_ ? block_->height : 0; }
size_t InputBuffer::size() const {
  return block_ ? size_t{3} * static_cast<size_t>(block_->width) * block_->height : 0;
}

struct InputPool::State {
  std::mutex mu;
  std::vector<std::unique_ptr<InputBuffer::Block>> free;
  int keep = 0;
  int64_t allocations = 0;
  int ring_slots = 0;
  std::shared_ptr<Ring> ring;  // made at the first AcquireInSequence after UseRing
  int64_t ring_misses = 0;

  void GiveBack(InputBuffer::Block* b) {
    std::unique_ptr<InputBuffer::Block> block(b);
    std::lock_guard<std::mutex> lock(mu);
    if (block->ring) {
      block->ring->out[static_cast<size_t>(block->slot)] = false;
    } else if (static_cast<int>(free.size()) < keep) {
      free.push_back(std::move(block));
    }
  }
};

namespace {

InputPool::Memory HeapMemory(size_t bytes) {
  const size_t rounded = (bytes + 63) / 64 * 64;
  void* p = std::aligned_alloc(64, rounded);
  if (p == nullptr) throw std::bad_alloc();
  return InputPool::Memory{static_cast<float*>(p), std::shared_ptr<void>(p, std::free)};
}

}  // namespace

InputPool::InputPool(int width, int height, Allocator allocator, int keep)
    : width_(width),
      height_(height),
      allocator_(allocator ? std::move(allocator) : Allocator(HeapMemory)),
      state_(std::make_shared<State>()) {
  state_->keep = keep;
}

InputPool::~InputPool() = default;

void InputPool::UseRing(int slots) {
  std::lock_guard<std::mutex> lock(state_->mu);
  slots = std::max(0, slots);
  if (slots == state_->ring_slots) return;
  state_->ring_slots = slots;
  state_->ring.reset();  // buffers still out keep the old one alive until they go
}

int InputPool::ring_slots() const {
  std::lock_guard<std::mutex> lock(state_->mu);
  return state_->ring_slots;
}

InputBuffer InputPool::AcquireInSequence(uint64_t sequence) {
  const size_t floats = size_t{3} * static_cast<size_t>(width_) * height_;
  std::unique_ptr<InputBuffer::Block> block;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    if (state_->ring_slots > 0) {
      if (!state_->ring) {
        // Once per ring (under the lock: a second caller waits rather than allocating twice).
        auto ring = std::make_shared<Ring>();
        ring->memory = allocator_(sizeof(float) * floats * state_->ring_slots);
        ring->out.assign(static_cast<size_t>(state_->ring_slots), false);
        state_->ring = std::move(ring);
        ++state_->allocations;
      }
      const size_t slot =
          static_cast<size_t>(sequence % static_cast<uint64_t>(state_->ring_slots));
      if (state_->ring->out[slot]) {
        ++state_->ring_misses;
      } else {
        state_->ring->out[slot] = true;
        block = std::make_unique<InputBuffer::Block>();
        block->width = width_;
        block->height = height_;
        block->ring = state_->ring;
        block->slot = static_cast<int>(slot);
        block->memory = Memory{state_->ring->memory.data + slot * floats, nullptr};
      }
    }
  }
  if (!block) return Acquire();  // no ring, or the slot is out (Acquire takes the lock itself)
  return Lend(std::move(block));
}

bool InputPool::Adjacent(const std::vector<InputBuffer>& buffers) {
  for (size_t i = 1; i < buffers.size(); ++i) {
    if (buffers[i].empty() || buffers[0].empty() || buffers[i].size() != buffers[0].size() ||
        buffers[i].data() != buffers[0].data() + i * buffers[0].size()) {
      return false;
    }
  }
  return true;
}

InputBuffer InputPool::Acquire() {
  std::unique_ptr<InputBuffer::Block> block;
  {
    std::lock_guard<std::mutex> lock(state_->mu);
    if (!state_->free.empty()) {
      block = std::move(state_->free.back());
      state_->free.pop_back();
    }
  }
  if (!block) {
    block = std::make_unique<InputBuffer::Block>();
    block->width = width_;
    block->height = height_;
    block->memory = allocator_(sizeof(float) * 3 * static_cast<size_t>(width_) * height_);
    std::lock_guard<std::mutex> lock(state_->mu);
    ++state_->allocations;
  }
  return Lend(std::move(block));
}

InputBuffer InputPool::Lend(std::unique_ptr<InputBuffer::Block> block) {
  InputBuffer out;
  std::shared_ptr<State> state = state_;
  out.block_ = std::shared_ptr<InputBuffer::Block>(
      block.release(), [state](InputBuffer::Block* b) { state->GiveBack(b); });
  return out;
}

int64_t InputPool::allocations() const {
  std::lock_guard<std::mutex> lock(state_->mu);
  return state_->allocations;
}

size_t InputPool::cached_bytes() const {
  std::lock_guard<std::mutex> lock(state_->mu);
  return state_->free.size() * sizeof(float) * 3 * static_cast<size_t>(width_) * height_;
}

int64_t InputPool::ring_misses() const {
  std::lock_guard<std::mutex> lock(state_->mu);
  return state_->ring_misses;
}

}  // namespace sm4depth
