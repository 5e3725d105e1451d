#include "sm4depth/model_input.h"

#include <cstdlib>
#include <mutex>
#include <new>
#include <utility>
#include <vector>

namespace sm4depth {

struct InputBuffer::Block {
  InputPool::Memory memory;
  int width = 0, height = 0;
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

  void GiveBack(InputBuffer::Block* b) {
    std::unique_ptr<InputBuffer::Block> block(b);
    std::lock_guard<std::mutex> lock(mu);
    if (static_cast<int>(free.size()) < keep) free.push_back(std::move(block));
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

}  // namespace sm4depth
