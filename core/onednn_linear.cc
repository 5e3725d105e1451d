#include "onednn_linear.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cstdlib>
#include <cstring>
#include <map>
#include <mutex>
#include <stdexcept>
#include <unordered_map>
#include <utility>

#include "sm4depth/depth_model.h"

#ifdef SM4DEPTH_HAVE_ONEDNN
#include <dnnl.hpp>
#endif

namespace sm4depth {

#ifdef SM4DEPTH_HAVE_ONEDNN

namespace {

using dt = dnnl::memory::data_type;
using tag = dnnl::memory::format_tag;

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// What each primitive writes: the output type and its epilogue.
enum Kind { kBf16 = 0, kBf16Gelu = 1, kFloat = 2, kFloatPlusResidual = 3 };

}  // namespace

struct PackedLinear::Impl {
  int64_t n = 0, k = 0;
  bool has_bias = false;
  dt type = dt::bf16;  // of the input and the weights
  dnnl::memory::desc weights_desc;
  dnnl::memory weights;  // bf16: oneDNN's blocked layout, allocated by oneDNN; fp32: plain
  at::Tensor weight;     // fp32: the layer's own weight tensor, which `weights` reads
  at::Tensor bias;       // fp32 (N): added to the fp32 accumulators
  std::mutex mu;
  std::map<std::pair<int64_t, int>, dnnl::matmul> primitives;  // by (rows, Kind)

  dnnl::matmul Primitive(int64_t m, Kind kind) {
    std::lock_guard<std::mutex> lock(mu);
    auto it = primitives.find({m, kind});
    if (it != primitives.end()) return it->second;
    const bool float_out = type == dt::f32 || kind == kFloat || kind == kFloatPlusResidual;
    dnnl::memory::desc src({m, k}, type, tag::ab);
    dnnl::memory::desc dst({m, n}, float_out ? dt::f32 : dt::bf16, tag::ab);
    dnnl::post_ops post;
    if (kind == kBf16Gelu) post.append_eltwise(1.f, dnnl::algorithm::eltwise_gelu_erf, 0.f, 0.f);
    if (kind == kFloatPlusResidual) {
      post.append_binary(dnnl::algorithm::binary_add, dnnl::memory::desc({m, n}, dt::f32, tag::ab));
    }
    dnnl::primitive_attr attr;
    attr.set_post_ops(post);
    auto desc = has_bias ? dnnl::matmul::desc(src, weights_desc,
                                              dnnl::memory::desc({1, n}, dt::f32, tag::ab), dst)
                         : dnnl::matmul::desc(src, weights_desc, dst);
    dnnl::matmul prim(dnnl::matmul::primitive_desc(desc, attr, Engine()));
    primitives.emplace(std::make_pair(m, static_cast<int>(kind)), prim);
    return prim;
  }
};

PackedLinear::PackedLinear(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
PackedLinear::~PackedLinear() = default;

std::shared_ptr<const PackedLinear> PackedLinear::Create(const at::Tensor& weight,
                                                         const at::Tensor& bias,
                                                         at::ScalarType type) {
  if (const char* off = std::getenv("SM4DEPTH_DISABLE_ONEDNN_LINEAR"); off && *off && *off != '0') {
    return nullptr;
  }
  if (!weight.device().is_cpu() || weight.dim() != 2 || weight.scalar_type() != at::kFloat) {
    return nullptr;
  }
  if (type != at::kFloat && (type != at::kBFloat16 || !CpuSupportsBf16())) return nullptr;
  try {
    auto impl = std::make_unique<Impl>();
    impl->n = weight.size(0);
    impl->k = weight.size(1);
    impl->has_bias = bias.defined();
    if (impl->has_bias) impl->bias = bias.detach().to(at::kFloat).contiguous();
    const int64_t n = impl->n, k = impl->k;
    if (type == at::kFloat) {
      // fp32 reads the layer's own weights in place: (N, K) row-major is (K, N) "ba". Packing
      // them would gain about 6 % more at the stage-3 shapes for a second copy of every
      // weight (350 MB for base07).
      impl->type = dt::f32;
      impl->weight = weight.detach().contiguous();
      impl->weights_desc = dnnl::memory::desc({k, n}, dt::f32, tag::ba);
      dnnl::matmul::primitive_desc probe(
          dnnl::matmul::desc(dnnl::memory::desc({1, k}, dt::f32, tag::ab), impl->weights_desc,
                             dnnl::memory::desc({1, n}, dt::f32, tag::ab)),
          Engine());
      if (std::strncmp(probe.impl_info_str(), "ref", 3) == 0) return nullptr;
      impl->weights = dnnl::memory(impl->weights_desc, Engine(), impl->weight.data_ptr());
      return std::shared_ptr<const PackedLinear>(new PackedLinear(std::move(impl)));
    }
    // The layout the matmul wants for these bf16 weights. It does not depend on the row count
    // (checked with oneDNN 2.6 for 1 to 16464 rows at every base07 shape), so every
    // primitive made later for another row count reads the same packed copy.
    dnnl::matmul::primitive_desc probe(
        dnnl::matmul::desc(dnnl::memory::desc({1, k}, dt::bf16, tag::ab),
                           dnnl::memory::desc({k, n}, dt::bf16, tag::any),
                           dnnl::memory::desc({1, n}, dt::bf16, tag::ab)),
        Engine());
    // oneDNN's reference kernels would be far slower than ATen's path: only its own
    // AVX512-BF16 (or AMX) kernels are worth it.
    if (std::strncmp(probe.impl_info_str(), "ref", 3) == 0) return nullptr;
    impl->weights_desc = probe.weights_desc();
    impl->weights = dnnl::memory(impl->weights_desc, Engine());
    at::Tensor w16 = weight.detach().to(at::kBFloat16).contiguous();  // (N, K) = (K, N) "ba"
    dnnl::memory plain({{k, n}, dt::bf16, tag::ba}, Engine(), w16.data_ptr());
    dnnl::stream stream(Engine());
    dnnl::reorder(plain, impl->weights).execute(stream, plain, impl->weights);
    stream.wait();
    return std::shared_ptr<const PackedLinear>(new PackedLinear(std::move(impl)));
  } catch (const dnnl::error&) {
    return nullptr;  // ATen's path, as before
  }
}

at::Tensor PackedLinear::Forward(const at::Tensor& x, bool gelu, const at::Tensor& residual,
                                 bool float_out) const {
  Impl& impl = *impl_;
  const bool fp32 = impl.type == dt::f32;
  const at::Tensor in = x.to(fp32 ? at::kFloat : at::kBFloat16).contiguous();
  TORCH_CHECK(in.dim() >= 1 && in.size(-1) == impl.k, "PackedLinear: input's last dimension is ",
              in.size(-1), ", the layer's ", impl.k);
  TORCH_CHECK(!(gelu && residual.defined()), "PackedLinear: GELU or a residual, not both");
  const int64_t m = in.numel() / impl.k;
  std::vector<int64_t> sizes = in.sizes().vec();
  sizes.back() = impl.n;
  const Kind kind = residual.defined() ? kFloatPlusResidual
                    : float_out        ? kFloat
                    : gelu             ? kBf16Gelu
                                       : kBf16;
  const bool out_float = fp32 || kind == kFloat || kind == kFloatPlusResidual;
  at::Tensor out = at::empty(sizes, in.options().dtype(out_float ? at::kFloat : at::kBFloat16));
  at::Tensor res;
  if (residual.defined()) {
    res = residual.to(at::kFloat).contiguous();
    TORCH_CHECK(res.numel() == out.numel(), "PackedLinear: residual has ", res.numel(),
                " elements, the output ", out.numel());
  }
  dnnl::matmul prim = impl.Primitive(m, kind);
  // oneDNN runs on the calling thread's OpenMP team: give this thread LibTorch's intra-op
  // thread count first, as ATen's own parallel regions do.
  at::internal::lazy_init_num_threads();
  const dnnl::memory::desc out_desc({m, impl.n}, out_float ? dt::f32 : dt::bf16, tag::ab);
  std::unordered_map<int, dnnl::memory> args = {
      {DNNL_ARG_SRC, dnnl::memory({{m, impl.k}, impl.type, tag::ab}, Engine(), in.data_ptr())},
      {DNNL_ARG_WEIGHTS, impl.weights},
      {DNNL_ARG_DST, dnnl::memory(out_desc, Engine(), out.data_ptr())}};
  if (impl.has_bias) {
    args.emplace(DNNL_ARG_BIAS, dnnl::memory({{1, impl.n}, dt::f32, tag::ab}, Engine(),
                                             impl.bias.data_ptr()));
  }
  if (res.defined()) {
    args.emplace(DNNL_ARG_ATTR_MULTIPLE_POST_OP(0) | DNNL_ARG_SRC_1,
                 dnnl::memory({{m, impl.n}, dt::f32, tag::ab}, Engine(), res.data_ptr()));
  }
  // One stream per thread: a oneDNN CPU stream runs the primitive on the calling thread.
  thread_local dnnl::stream stream(Engine());
  prim.execute(stream, args);
  stream.wait();
  return out;
}

#else  // !SM4DEPTH_HAVE_ONEDNN

struct PackedLinear::Impl {};
PackedLinear::PackedLinear(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
PackedLinear::~PackedLinear() = default;
std::shared_ptr<const PackedLinear> PackedLinear::Create(const at::Tensor&, const at::Tensor&,
                                                         at::ScalarType) {
  return nullptr;
}
at::Tensor PackedLinear::Forward(const at::Tensor&, bool, const at::Tensor&, bool) const {
  throw std::logic_error("PackedLinear: built without oneDNN");
}

#endif  // SM4DEPTH_HAVE_ONEDNN

}  // namespace sm4depth
