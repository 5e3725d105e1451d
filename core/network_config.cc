#include <cmath>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "infer_config.h"
#include "sm4depth/network_config.h"

namespace sm4depth {

bool NetworkConfig::operator==(const NetworkConfig& o) const {
  return embed_dim == o.embed_dim && depths == o.depths && heads == o.heads &&
         window == o.window && pst_dim == o.pst_dim && pst_heads == o.pst_heads &&
         pst_layers == o.pst_layers && pst_ff == o.pst_ff && pst_patch_sizes == o.pst_patch_sizes &&
         reg_mid == o.reg_mid && bins == o.bins && range_domains == o.range_domains &&
         decoder == o.decoder && decoder_last == o.decoder_last &&
         refine_hidden == o.refine_hidden && stage_refine_hidden == o.stage_refine_hidden &&
         pst_max_tokens == o.pst_max_tokens;
}

std::string NetworkConfig::DebugString() const {
  return absl::StrCat("embed_dim=", embed_dim, " depths=", absl::StrJoin(depths, ","),
                      " heads=", absl::StrJoin(heads, ","), " window=", window,
                      " pst=", pst_dim, "/", pst_heads, "/", pst_layers, "/", pst_ff,
                      " reg_mid=", reg_mid, " bins=", bins, " K=", range_domains,
                      " decoder=", absl::StrJoin(decoder, ","), "/", decoder_last, "/",
                      refine_hidden);
}

absl::StatusOr<NetworkConfig> NamedVariant(absl::string_view name) {
  NetworkConfig c;  // defaults are base07
  if (name == "base07") return c;
  if (name == "large07") {
    c.embed_dim = 192;
    c.heads = {6, 12, 24, 48};
    return c;
  }
  if (name == "tiny") {
    c.embed_dim = 16;
    c.depths = {2, 2, 4, 2};
    c.heads = {1, 2, 4, 8};
    c.pst_dim = 32;
    c.pst_layers = 2;
    c.pst_ff = 64;
    c.reg_mid = 64;
    c.bins = 64;
    c.decoder = {48, 24, 12, 8};
    c.decoder_last = 4;
    c.refine_hidden = 8;
    c.stage_refine_hidden = {96, 48, 24, 16};
    return c;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown variant '", name, "' (known: base07, large07, tiny)"));
}

std::string VariantName(const NetworkConfig& config) {
  for (const char* name : {"base07", "large07", "tiny"}) {
    if (config == *NamedVariant(name)) return name;
  }
  return "custom";
}

StageGrids ComputeStageGrids(const NetworkConfig&, int input_height, int input_width) {
  StageGrids g;
  g.h[0] = (input_height + 3) / 4;
  g.w[0] = (input_width + 3) / 4;
  for (int i = 1; i < 4; ++i) {
    g.h[i] = (g.h[i - 1] + 1) / 2;
    g.w[i] = (g.w[i - 1] + 1) / 2;
  }
  return g;
}

absl::Status CheckInputSize(const NetworkConfig& config, int input_height, int input_width) {
  if (input_height < 32 || input_width < 32 || input_height > 4096 || input_width > 4096) {
    return absl::InvalidArgumentError(absl::StrCat("input size ", input_width, "x", input_height,
                                                   " is outside 32..4096 on a side"));
  }
  StageGrids g = ComputeStageGrids(config, input_height, input_width);
  const int h = g.h[3], w = g.w[3];
  for (int p : config.pst_patch_sizes) {
    const int rows = (h + p - 1) / p;
    const int cells = (h / p) * (w / p);
    if (cells == 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "input size ", input_width, "x", input_height, ": the deepest feature grid ", h, "x", w,
          " is smaller than the scene transformer's ", p, "x", p, " patch"));
    }
    // TRAP (MODEL.md): the authors reshape each token grid to (ceil(h/P), -1); that only
    // exists when ceil(h/P) divides the token count. Refuse sizes where it does not.
    if (cells % rows != 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "input size ", input_width, "x", input_height, " is not supported: the scene "
          "transformer's ", p, "x", p, " stage has ", cells, " tokens, which the authors' reshape "
          "to ", rows, " rows cannot split (the default 564x424 works)"));
    }
    if (p == 1 && cells + config.range_domains + 1 > config.pst_max_tokens) {
      return absl::InvalidArgumentError(absl::StrCat(
          "input size ", input_width, "x", input_height, " is too large: the deepest grid ", h,
          "x", w, " has ", cells, " cells, the positional table allows ",
          config.pst_max_tokens - config.range_domains - 1));
    }
  }
  return absl::OkStatus();
}

namespace {

class ShapeReader {
 public:
  explicit ShapeReader(const StateDict& d) : d_(d) {}

  // The shape of a tensor that must exist with the given rank.
  absl::StatusOr<std::vector<int64_t>> Shape(const std::string& name, size_t rank) const {
    const TensorRecord* t = d_.Find(name);
    if (t == nullptr) {
      return absl::InvalidArgumentError(absl::StrCat(
          "missing key ", name, ": not an SM4Depth checkpoint (cannot infer the architecture)"));
    }
    if (t->shape.size() != rank) {
      return absl::InvalidArgumentError(absl::StrCat("shape mismatch for key ", name, ": ",
                                                     ShapeString(t->shape), " is not rank ",
                                                     rank));
    }
    return t->shape;
  }
  bool Has(const std::string& name) const { return d_.Find(name) != nullptr; }

 private:
  const StateDict& d_;
};

}  // namespace

absl::StatusOr<NetworkConfig> InferNetworkConfig(const StateDict& dict) {
  ShapeReader r(dict);
  NetworkConfig c;
#define SM4_SHAPE(var, name, rank)        \
  auto var##_or = r.Shape(name, rank);    \
  if (!var##_or.ok()) return var##_or.status(); \
  const std::vector<int64_t>& var = *var##_or

  SM4_SHAPE(patch, "backbone.patch_embed.proj.weight", 4);
  c.embed_dim = static_cast<int>(patch[0]);
  for (int i = 0; i < 4; ++i) {
    int depth = 0;
    while (r.Has(absl::StrCat("backbone.layers.", i, ".blocks.", depth, ".norm1.weight"))) ++depth;
    if (depth == 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("missing key backbone.layers.", i, ".blocks.0.norm1.weight"));
    }
    c.depths[i] = depth;
    SM4_SHAPE(table, absl::StrCat("backbone.layers.", i, ".blocks.0.attn.relative_position_bias_table"), 2);
    c.heads[i] = static_cast<int>(table[1]);
    int side = static_cast<int>(std::lround(std::sqrt(static_cast<double>(table[0]))));
    if (side * side != table[0] || side % 2 == 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "relative_position_bias_table of stage ", i, " has ", table[0],
          " rows, not (2w-1)^2 for a window w"));
    }
    c.window = (side + 1) / 2;
  }
  SM4_SHAPE(head, "pst.head.weight", 2);
  c.range_domains = static_cast<int>(head[0]);
  c.pst_dim = static_cast<int>(head[1]);
  SM4_SHAPE(reg0, "pst.regressor.0.weight", 2);
  c.reg_mid = static_cast<int>(reg0[0]);
  SM4_SHAPE(reg4, "pst.regressor.4.weight", 2);
  c.bins = static_cast<int>(reg4[0]);
  SM4_SHAPE(lin1, "pst.stages.0.0.transformer_encoder.layers.0.linear1.weight", 2);
  c.pst_ff = static_cast<int>(lin1[0]);
  int layers = 0;
  while (r.Has(absl::StrCat("pst.stages.0.0.transformer_encoder.layers.", layers,
                            ".linear1.weight"))) {
    ++layers;
  }
  c.pst_layers = layers;
  for (int s = 0; s < 3; ++s) {
    SM4_SHAPE(conv, absl::StrCat("pst.stages.", s, ".0.embedding_convPxP.weight"), 4);
    c.pst_patch_sizes[s] = static_cast<int>(conv[2]);
  }
  SM4_SHAPE(pos, "pst.stages.0.0.positional_encodings", 2);
  c.pst_max_tokens = static_cast<int>(pos[0]);
  for (int s = 0; s < 4; ++s) {
    SM4_SHAPE(skip, absl::StrCat("decoder.skip_connect.conv", 4 - s, ".weight"), 4);
    c.decoder[s] = static_cast<int>(skip[0]);
    SM4_SHAPE(rrm, absl::StrCat("decoder.refinenet", 4 - s, ".RRM.rrm.0.weight"), 4);
    c.stage_refine_hidden[s] = static_cast<int>(rrm[0]);
  }
  SM4_SHAPE(last, "decoder.refinenet1.conv_out.weight", 4);
  c.decoder_last = static_cast<int>(last[0]);
  SM4_SHAPE(out_rrm, "decoder.refine_out.rrm.0.weight", 4);
  c.refine_hidden = static_cast<int>(out_rrm[0]);
#undef SM4_SHAPE
  if (c.pst_dim % c.pst_heads != 0) {
    return absl::InvalidArgumentError(absl::StrCat("scene transformer width ", c.pst_dim,
                                                   " is not a multiple of its 4 heads"));
  }
  for (int i = 0; i < 4; ++i) {
    int dim = c.embed_dim << i;
    if (dim % c.heads[i] != 0) {
      return absl::InvalidArgumentError(absl::StrCat("stage ", i, " width ", dim,
                                                     " is not a multiple of its ", c.heads[i],
                                                     " heads"));
    }
  }
  return c;
}

}  // namespace sm4depth
