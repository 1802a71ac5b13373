#include "backend_vulkan.h"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <set>
#include <tuple>

#include "backend_cpu.h"
#include "error.h"

namespace scalehp {

namespace {
struct Block {
  int id;  // TensorId, or -(node+2) for a node's scratch
  uint64_t bytes;
  int first, last;  // node indices, inclusive
  uint64_t offset = 0;
};

uint64_t tensor_bytes(const GraphTensor& t) { return uint64_t(numel(t.shape)) * dtype_size(t.dtype); }
}  // namespace

Arena& SharedActivations::reserve(uint64_t bytes) {
  if (arena_ && arena_->size() >= bytes) return *arena_;
  // Recordings hold descriptors and buffer views of the old arena: drop them
  // before freeing it, so that the old and the new arena never coexist.
  for (auto& [b, u] : users_) {
    b->drop_recording();
    u.overwritten_below = ~uint64_t(0);  // the reallocation lost everything
  }
  arena_.reset();
  arena_ = std::make_unique<Arena>(ctx_, bytes, name_);
  ++generation_;
  return *arena_;
}

void SharedActivations::use(VulkanBackend* who, uint64_t bytes) {
  for (auto& [b, u] : users_)
    if (b == who) u.overwritten_below = 0;
    else u.overwritten_below = std::max(u.overwritten_below, bytes);
}

bool SharedWeights::Key::operator<(const Key& o) const {
  return std::tie(name, packed, shape, dtype, nbytes, hash) < std::tie(o.name, o.packed, o.shape, o.dtype, o.nbytes, o.hash);
}

SharedWeights::Key SharedWeights::key(const std::string& name, bool packed, const HostTensor& value) {
  uint64_t h = 14695981039346656037ull;  // FNV-1a, 64 bits
  for (uint8_t b : value.bytes) h = (h ^ b) * 1099511628211ull;
  return Key{name, packed, value.shape, value.dtype, value.nbytes(), h};
}

uint64_t SharedWeights::bytes() const {
  uint64_t n = 0;
  for (const auto& [k, e] : entries_) n += e.footprint;
  return n;
}

std::vector<SharedWeights::Entry> SharedWeights::acquire(const std::vector<Key>& keys,
                                                         const std::vector<const HostTensor*>& values,
                                                         std::vector<size_t>* user_chunks) {
  const uint64_t a = ctx_.alignment();
  auto footprint = [&](uint64_t bytes) { return align_up(std::max<uint64_t>(bytes, 16), a); };
  // The weights not on the device yet (each once) go up in one new chunk.
  std::vector<size_t> fresh;
  std::map<Key, size_t> pending;
  uint64_t total = 0;
  for (size_t i = 0; i < keys.size(); ++i)
    if (!entries_.count(keys[i]) && pending.emplace(keys[i], i).second) {
      fresh.push_back(i);
      total += footprint(values[i]->nbytes());
    }
  if (!fresh.empty()) {
    const size_t id = next_chunk_;
    Chunk chunk;
    chunk.arena = std::make_unique<Arena>(ctx_, total, name_);
    // Unmapped weights (a discrete GPU) go up through one staging arena and
    // one command buffer of copies; mapped ones are a memcpy in place.
    std::unique_ptr<Arena> staging;
    if (!chunk.arena->mapped()) {
      staging = std::make_unique<Arena>(ctx_, total, name_ + " staging", true);
      if (!staging->mapped()) throw Error("no host-visible memory for staging the weights");
    }
    std::vector<VkBufferCopy> copies;
    std::vector<std::pair<Key, Entry>> added;
    for (size_t i : fresh) {
      const HostTensor& v = *values[i];
      BufferRange r = chunk.arena->allocate(v.nbytes(), keys[i].name + (keys[i].packed ? " (packed)" : ""));
      if (!staging) {
        upload(r, v.bytes.data(), v.nbytes());
      } else {
        std::memcpy(static_cast<char*>(staging->mapped()) + r.offset, v.bytes.data(), v.nbytes());
        if (v.nbytes()) copies.push_back({r.offset, r.offset, v.nbytes()});
      }
      added.push_back({keys[i], Entry{id, r, footprint(v.nbytes())}});
    }
    if (staging && !copies.empty())
      ctx_.run_once([&](VkCommandBuffer cb) {
        vkCmdCopyBuffer(cb, staging->buffer(), chunk.arena->buffer(), uint32_t(copies.size()), copies.data());
        transfer_write_barrier(cb);
      });
    for (auto& [k, e] : added) {
      entries_.emplace(k, e);
      chunk.keys.push_back(k);
    }
    uploads_ += added.size();
    chunks_.emplace(id, std::move(chunk));
    ++next_chunk_;
  }
  std::vector<Entry> r;
  std::set<size_t> held;
  for (const Key& k : keys) {
    r.push_back(entries_.at(k));
    held.insert(r.back().chunk);
  }
  for (size_t c : held) {
    ++chunks_.at(c).users;
    user_chunks->push_back(c);
  }
  return r;
}

void SharedWeights::release(const std::vector<size_t>& chunks) {
  for (size_t c : chunks) {
    auto it = chunks_.find(c);
    if (it == chunks_.end() || --it->second.users > 0) continue;
    for (const Key& k : it->second.keys) entries_.erase(k);
    chunks_.erase(it);
  }
}

VulkanBackend::VulkanBackend(Context& ctx, const Graph& graph, VulkanOptions options)
    : ctx_(ctx), graph_(graph), options_(options) {
  if (options_.shared && !options_.keep_all) {
    shared_ = options_.shared;
    shared_->attach(this);
  }
  const auto& tensors = graph.tensors();
  // A weight goes up as it is only when some node reads it unpacked (an op
  // without OpDef::pack, or one whose pack declines); every node that packs
  // it gets a packed copy, shared by the nodes whose packed bytes are equal.
  struct Packed {
    TensorId tensor;
    HostTensor value;
    std::vector<std::pair<size_t, size_t>> users;  // (node, input)
  };
  std::vector<Packed> packed;
  std::vector<bool> raw(tensors.size(), false);
  for (size_t n = 0; n < graph.nodes().size(); ++n) {
    const GraphNode& node = graph.nodes()[n];
    for (size_t i = 0; i < node.inputs.size(); ++i) {
      TensorId t = node.inputs[i];
      if (t == kNoTensor || tensors[size_t(t)].kind != GraphTensor::Weight) continue;
      HostTensor p = node.op->pack ? node.op->pack(ctx, i, tensors[size_t(t)].value, node.attrs) : HostTensor{};
      if (p.bytes.empty()) {
        raw[size_t(t)] = true;
        continue;
      }
      auto same = std::find_if(packed.begin(), packed.end(), [&](const Packed& q) {
        return q.tensor == t && q.value.shape == p.shape && q.value.dtype == p.dtype && q.value.bytes == p.bytes;
      });
      if (same != packed.end()) same->users.push_back({n, i});
      else packed.push_back({t, std::move(p), {{n, i}}});
    }
  }
  std::vector<SharedWeights::Key> keys;
  std::vector<const HostTensor*> values;
  for (const Packed& p : packed) {
    keys.push_back(SharedWeights::key(tensors[size_t(p.tensor)].name, true, p.value));
    values.push_back(&p.value);
  }
  for (size_t i = 0; i < tensors.size(); ++i)
    if (raw[i]) {
      keys.push_back(SharedWeights::key(tensors[i].name, false, tensors[i].value));
      values.push_back(&tensors[i].value);
    }
  weights_ = options_.weights ? options_.weights : std::make_shared<SharedWeights>(ctx);
  const uint64_t before = weights_->bytes();
  const std::vector<SharedWeights::Entry> got = weights_->acquire(keys, values, &weight_chunks_);
  uploaded_weight_bytes_ = weights_->bytes() - before;
  for (const SharedWeights::Entry& e : got) weight_bytes_ += e.footprint;
  size_t k = 0;
  for (const Packed& p : packed) {
    for (const auto& key : p.users) packed_[key] = got[k].range;
    ++k;
  }
  ranges_.resize(tensors.size());
  for (size_t i = 0; i < tensors.size(); ++i)
    if (raw[i]) ranges_[i] = got[k++].range;
}

VulkanBackend::~VulkanBackend() {
  if (shared_) shared_->detach(this);
  weights_->release(weight_chunks_);
}

BufferRange VulkanBackend::packed_range(size_t node, size_t input) const {
  auto p = packed_.find({node, input});
  return p == packed_.end() ? BufferRange{} : p->second;
}

void VulkanBackend::plan() {
  const auto& tensors = graph_.tensors();
  const auto& nodes = graph_.nodes();
  const int end = int(nodes.size());
  const uint64_t a = ctx_.alignment();
  seq_.reset();
  ranges_.resize(tensors.size());
  readable_.assign(tensors.size(), true);
  input_set_.assign(tensors.size(), false);

  // Inputs: their own host-visible arena.
  uint64_t in_bytes = 0;
  for (const GraphTensor& t : tensors)
    if (t.kind == GraphTensor::Input) in_bytes += align_up(std::max<uint64_t>(tensor_bytes(t), 16), a);
  inputs_ = std::make_unique<Arena>(ctx_, in_bytes, "inputs", true);
  for (size_t i = 0; i < tensors.size(); ++i)
    if (tensors[i].kind == GraphTensor::Input)
      ranges_[i] = inputs_->allocate(tensor_bytes(tensors[i]), tensors[i].name);

  // Aliases (VulkanOptions::views), at offsets every binding allows. First
  // joins: a concat whose parts are all intermediates made for it has each
  // part written in place in its output. Then views: an output that names a
  // run of its input's bytes (OpDef::view), unless it is such a part (then
  // its copy writes into the concat). parent[t]: the tensor whose bytes t is
  // part of, and where; view_of_ resolves the chains to their roots.
  struct Parent {
    TensorId of = -1;
    uint64_t offset = 0;
  };
  std::vector<Parent> parent(tensors.size());
  view_node_.assign(nodes.size(), false);
  std::vector<std::vector<Shape>> in_shapes(nodes.size());
  for (int n = 0; n < end; ++n) in_shapes[size_t(n)] = graph_.input_shapes(nodes[size_t(n)]);
  for (int n = 0; options_.views && n < end; ++n) {
    const GraphNode& node = nodes[size_t(n)];
    if (!node.op->joins || node.outputs.size() != 1) continue;
    const std::vector<int64_t> at = node.op->joins(in_shapes[size_t(n)], node.attrs);
    bool ok = at.size() == node.inputs.size();
    for (size_t i = 0; ok && i < node.inputs.size(); ++i) {
      const TensorId t = node.inputs[i];
      if (t == kNoTensor) continue;
      const uint64_t bytes = uint64_t(std::max<int64_t>(at[i], 0)) * dtype_size(tensors[size_t(t)].dtype);
      ok = at[i] >= 0 && bytes % a == 0 && tensors[size_t(t)].kind == GraphTensor::Intermediate &&
           parent[size_t(t)].of < 0 && std::count(node.inputs.begin(), node.inputs.end(), t) == 1;
    }
    if (!ok) continue;
    for (size_t i = 0; i < node.inputs.size(); ++i)
      if (node.inputs[i] != kNoTensor)
        parent[size_t(node.inputs[i])] = {
            node.outputs[0], uint64_t(at[i]) * dtype_size(tensors[size_t(node.inputs[i])].dtype)};
    view_node_[size_t(n)] = true;
  }
  auto resolve = [&](TensorId t) {
    ViewOf v{t, 0};
    while (parent[size_t(v.root)].of >= 0) {
      v.offset += parent[size_t(v.root)].offset;
      v.root = parent[size_t(v.root)].of;
    }
    return v;
  };
  for (int n = 0; options_.views && n < end; ++n) {
    const GraphNode& node = nodes[size_t(n)];
    if (!node.op->view || node.outputs.size() != 1 || node.inputs.empty() || node.inputs[0] == kNoTensor)
      continue;
    const TensorId src = node.inputs[0], out = node.outputs[0];
    const int64_t first = node.op->view(in_shapes[size_t(n)], node.attrs);
    if (first < 0 || parent[size_t(out)].of >= 0) continue;
    const uint64_t bytes = uint64_t(first) * dtype_size(tensors[size_t(src)].dtype);
    const GraphTensor::Kind kind = tensors[size_t(resolve(src).root)].kind;
    if ((kind != GraphTensor::Intermediate && kind != GraphTensor::Input) || bytes % a) continue;
    parent[size_t(out)] = {src, bytes};
    view_node_[size_t(n)] = true;
  }
  view_of_.assign(tensors.size(), ViewOf{});
  for (size_t i = 0; i < tensors.size(); ++i)
    if (parent[i].of >= 0) view_of_[i] = resolve(TensorId(i));
  auto root = [&](TensorId t) { return view_of_[size_t(t)].root >= 0 ? view_of_[size_t(t)].root : t; };

  // Lifetimes of intermediates and scratch; a view's readers and a kept view
  // extend its root's.
  std::vector<Block> blocks;
  std::vector<int> block_of(tensors.size(), -1);
  for (size_t i = 0; i < tensors.size(); ++i) {
    const GraphTensor& t = tensors[i];
    if (t.kind != GraphTensor::Intermediate || view_of_[i].root >= 0) continue;
    int last = (t.kept || options_.keep_all) ? end : t.producer;
    block_of[i] = int(blocks.size());
    blocks.push_back({int(i), align_up(std::max<uint64_t>(tensor_bytes(t), 16), a), t.producer, last});
  }
  // A part of a concat is written before its root exists as a tensor: the
  // root's bytes are live from the first part's producer on.
  for (size_t i = 0; i < tensors.size(); ++i) {
    if (view_of_[i].root < 0 || block_of[size_t(view_of_[i].root)] < 0) continue;
    Block& b = blocks[size_t(block_of[size_t(view_of_[i].root)])];
    if (tensors[i].kept || options_.keep_all) b.last = end;
    if (tensors[i].producer >= 0) b.first = std::min(b.first, tensors[i].producer);
  }
  for (int n = 0; n < end; ++n)
    for (TensorId t : nodes[size_t(n)].inputs)
      if (t != kNoTensor && block_of[size_t(root(t))] >= 0) {
        Block& b = blocks[size_t(block_of[size_t(root(t))])];
        b.last = std::max(b.last, n);
      }
  scratch_.assign(nodes.size(), BufferRange{});
  for (int n = 0; n < end; ++n) {
    const GraphNode& node = nodes[size_t(n)];
    if (!node.op->scratch_bytes) continue;
    uint64_t s = node.op->scratch_bytes(in_shapes[size_t(n)], node.attrs);
    if (s) blocks.push_back({-(n + 2), align_up(s, a), n, options_.keep_all ? end : n});
  }

  // Greedy by size: each block at the lowest offset that does not collide
  // with an already placed block whose lifetime intersects its own.
  std::vector<size_t> order(blocks.size());
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(),
                   [&](size_t x, size_t y) { return blocks[x].bytes > blocks[y].bytes; });
  // An arena of its own is one allocation up to maxMemoryAllocationSize; past
  // that the offsets are cut into segments of that size, each its own arena,
  // and no block straddles a segment's end (keep_all at 1280 px holds 4.4 GB).
  segment_ = shared_ ? 0 : ctx_.info().max_memory_allocation / a * a;
  std::vector<size_t> placed;
  peak_ = total_ = 0;
  for (size_t bi : order) {
    Block& b = blocks[bi];
    total_ += b.bytes;
    if (segment_ && b.bytes > segment_) {
      const std::string what =
          b.id >= 0 ? "tensor " + tensors[size_t(b.id)].name + " " + shape_str(tensors[size_t(b.id)].shape)
                    : "the scratch of node " + nodes[size_t(-b.id - 2)].name;
      throw InputError(what + " needs " + std::to_string(b.bytes) + " bytes in one allocation; " +
                       ctx_.info().name + " allows at most " + std::to_string(segment_) +
                       " (maxMemoryAllocationSize)" + kTooLargeForTheDevice);
    }
    std::vector<std::pair<uint64_t, uint64_t>> busy;
    for (size_t pi : placed) {
      const Block& p = blocks[pi];
      if (p.first <= b.last && b.first <= p.last) busy.push_back({p.offset, p.offset + p.bytes});
    }
    std::sort(busy.begin(), busy.end());
    // The lowest offset from `from` on that collides with no busy range.
    auto first_fit = [&](uint64_t from) {
      uint64_t off = from;
      for (auto& [s, e] : busy) {
        if (off + b.bytes <= s) break;
        off = std::max(off, e);
      }
      return off;
    };
    uint64_t off = first_fit(0);
    while (segment_ && off / segment_ != (off + b.bytes - 1) / segment_)
      off = first_fit((off / segment_ + 1) * segment_);
    b.offset = off;
    placed.push_back(bi);
    peak_ = std::max(peak_, off + b.bytes);
  }
  // A tensor stays readable after the run unless a later block reuses its bytes.
  for (const Block& b : blocks) {
    if (b.id < 0) continue;
    for (const Block& o : blocks)
      if (o.first > b.last && o.offset < b.offset + b.bytes && b.offset < o.offset + o.bytes) {
        readable_[size_t(b.id)] = false;
        break;
      }
  }

  for (size_t i = 0; i < tensors.size(); ++i)
    if (view_of_[i].root >= 0) readable_[i] = readable_[size_t(view_of_[i].root)];

  placement_.clear();
  for (const Block& b : blocks) placement_.push_back({b.id, b.offset, b.bytes});
  activations_.clear();
  if (!shared_ && (!segment_ || peak_ <= segment_)) {
    activations_.push_back(std::make_unique<Arena>(ctx_, peak_, "activations"));
  } else if (!shared_) {
    for (uint64_t start = 0; start < peak_; start += segment_)
      activations_.push_back(std::make_unique<Arena>(ctx_, std::min(segment_, peak_ - start),
                                                     "activations " + std::to_string(activations_.size())));
  }
  act_ = nullptr;
  planned_version_ = graph_.version();
  bind();
}

void VulkanBackend::bind() {
  const auto& tensors = graph_.tensors();
  if (shared_) {
    act_ = &shared_->reserve(peak_);
    bound_generation_ = shared_->generation();
  } else {
    act_ = activations_.front().get();
  }
  // The arena and offset within it of a planned offset.
  auto at = [&](uint64_t offset, uint64_t bytes) {
    if (shared_ || !segment_) return act_->at(offset, bytes);
    return activations_[size_t(offset / segment_)]->at(offset % segment_, bytes);
  };
  for (const Placed& p : placement_) {
    if (p.id >= 0)
      ranges_[size_t(p.id)] = at(p.offset, tensor_bytes(tensors[size_t(p.id)]));
    else
      scratch_[size_t(-p.id - 2)] = at(p.offset, p.bytes);
  }
  for (size_t i = 0; i < tensors.size(); ++i)
    if (const ViewOf& v = view_of_[i]; v.root >= 0) {
      const BufferRange& r = ranges_[size_t(v.root)];
      ranges_[i] = BufferRange{r.arena, r.offset + v.offset, tensor_bytes(tensors[i])};
    }
}

void VulkanBackend::record() {
  const auto& tensors = graph_.tensors();
  // Recorded aside and kept only whole: a node that throws (a window the kernel does not
  // take, a binding over a device limit) left the sequence half-recorded in seq_, and the
  // next run() submitted it, giving wrong results with no error.
  seq_.reset();
  auto seq = std::make_unique<Sequence>(ctx_, options_.timestamps);
  for (size_t n = 0; n < graph_.nodes().size(); ++n) {
    const GraphNode& node = graph_.nodes()[n];
    if (view_node_[n]) continue;  // its output names its input's bytes
    auto dev = [&](TensorId t) {
      DeviceTensor d;
      if (t == kNoTensor) return d;
      d.shape = tensors[size_t(t)].shape;
      d.dtype = tensors[size_t(t)].dtype;
      d.range = ranges_[size_t(t)];
      return d;
    };
    std::vector<DeviceTensor> in, out;
    for (TensorId t : node.inputs) in.push_back(dev(t));
    for (size_t i = 0; i < in.size(); ++i) {
      auto p = packed_.find({n, i});
      if (p != packed_.end()) in[i].range = p->second, in[i].packed = true;
    }
    for (TensorId t : node.outputs) out.push_back(dev(t));
    VulkanArgs args{ctx_, *seq, in, out, scratch_[n], node.attrs, node.name};
    try {
      node.op->vulkan(args);
    } catch (const InputError& e) {
      throw InputError("node " + node.name + " (" + node.op->name + "): " + e.what());
    } catch (const Error& e) {
      throw Error("node " + node.name + " (" + node.op->name + "): " + e.what());
    }
  }
  seq_ = std::move(seq);
  ++recordings_;
}

void VulkanBackend::prepare() {
  if (planned_version_ != graph_.version() || !act_) plan();
  if (shared_ && bound_generation_ != shared_->generation()) {
    // Another graph grew the shared arena since this one was recorded.
    bind();
    seq_.reset();
  }
  if (!seq_) record();
}

void VulkanBackend::submit() {
  if (shared_) shared_->use(this, peak_);
  seq_->submit();
}

void VulkanBackend::warm() {
  prepare();
  submit();
}

void VulkanBackend::set_input(const std::string& name, const HostTensor& value) {
  TensorId id = graph_.find(name);
  check_input(graph_.tensor(id), value);
  if (options_.check_values) graph_.check_values(id, value);  // what the kernels read as given
  if (planned_version_ != graph_.version() || !inputs_) plan();
  upload(ranges_[size_t(id)], value.bytes.data(), value.nbytes());
  input_set_[size_t(id)] = true;
}

void VulkanBackend::run() {
  prepare();
  for (size_t i = 0; i < graph_.tensors().size(); ++i)
    if (graph_.tensors()[i].kind == GraphTensor::Input && !input_set_[i])
      throw InputError("input " + graph_.tensors()[i].name + " " + shape_str(graph_.tensors()[i].shape) +
                       " is not set");
  submit();
}

std::string VulkanBackend::unreadable(TensorId id) const {
  const GraphTensor& t = graph_.tensor(id);
  const std::string& name = t.name;
  if (t.kind == GraphTensor::Weight) return "";
  if (!act_ || planned_version_ != graph_.version())
    return "tensor '" + name + "' has no value yet (run the graph first)";
  if (t.kind == GraphTensor::Input && !input_set_[size_t(id)]) return "input '" + name + "' has not been set";
  if (!readable_[size_t(id)])
    return "tensor '" + name +
           "' was overwritten: its memory is reused later in the graph (mark it with "
           "Graph::keep or run with VulkanOptions::keep_all)";
  if (shared_ && t.kind == GraphTensor::Intermediate && ranges_[size_t(id)].arena == act_ &&
      ranges_[size_t(id)].offset < shared_->overwritten_below(const_cast<VulkanBackend*>(this)))
    return "tensor '" + name +
           "' was overwritten: another graph that shares the activation arena ran after this one (read "
           "it before running the other graph, or run with VulkanOptions::keep_all)";
  return "";
}

bool VulkanBackend::readable(const std::string& name) const {
  return graph_.has(name) && unreadable(graph_.find(name)).empty();
}

HostTensor VulkanBackend::read(const std::string& name) {
  const TensorId id = graph_.find(name);
  const GraphTensor& t = graph_.tensor(id);
  if (t.kind == GraphTensor::Weight) return t.value;
  if (const std::string why = unreadable(id); !why.empty()) throw Error(why);
  HostTensor h(t.shape, t.dtype);
  download(ranges_[size_t(id)], h.bytes.data(), h.nbytes());
  return h;
}

void VulkanBackend::poison(uint32_t pattern) {
  prepare();
  if (shared_) {
    shared_->use(this, peak_);
    fill_pattern(BufferRange{act_, 0, peak_}, pattern);
    return;
  }
  for (const auto& arena : activations_) fill_pattern(BufferRange{arena.get(), 0, arena->size()}, pattern);
}

std::string VulkanBackend::stray_writes(uint32_t pattern) const {
  if (shared_) return "";
  struct Span {
    uint64_t begin, end;
    std::string name;
  };
  for (size_t a = 0; a < activations_.size(); ++a) {
    Arena* arena = activations_[a].get();
    std::vector<Span> spans;
    // A tensor's allocation is rounded up to 16 bytes, which a kernel's last vec4 may write.
    for (size_t t = 0; t < ranges_.size(); ++t)
      if (ranges_[t].arena == arena)
        spans.push_back(
            {ranges_[t].offset, ranges_[t].offset + align_up(ranges_[t].size, 16),
             "tensor '" + graph_.tensors()[t].name + "' " + shape_str(graph_.tensors()[t].shape)});
    for (size_t n = 0; n < scratch_.size(); ++n)
      if (scratch_[n].arena == arena)
        spans.push_back({scratch_[n].offset, scratch_[n].offset + scratch_[n].size,
                         "the scratch of node " + graph_.nodes()[n].name});
    std::sort(spans.begin(), spans.end(), [](const Span& x, const Span& y) { return x.begin < y.begin; });
    std::vector<uint32_t> words(size_t(arena->size() / 4));
    download(BufferRange{arena, 0, words.size() * 4}, words.data(), words.size() * 4);
    size_t s = 0;                  // the first span that may cover or follow the word
    const Span* before = nullptr;  // the last span that ends at or before it
    for (size_t w = 0; w < words.size(); ++w) {
      const uint64_t byte = uint64_t(w) * 4;
      while (s < spans.size() && spans[s].end <= byte) before = &spans[s++];
      bool covered = false;
      for (size_t k = s; k < spans.size() && spans[k].begin <= byte; ++k)
        covered = covered || byte < spans[k].end;
      if (covered || words[w] == pattern) continue;
      char value[16];
      std::snprintf(value, sizeof value, "0x%08x", words[w]);
      return "byte " + std::to_string(byte) + " of activation arena " + std::to_string(a) + " holds " +
             value +
             (before ? ", " + std::to_string(byte - before->end) + " bytes past the end of " + before->name
                     : std::string(", before every tensor"));
    }
  }
  return "";
}

std::vector<std::pair<std::string, double>> VulkanBackend::timings() const {
  std::vector<std::pair<std::string, double>> r;
  if (!seq_) return r;
  auto ms = seq_->dispatch_ms();
  for (size_t i = 0; i < ms.size() && i < seq_->labels().size(); ++i) r.push_back({seq_->labels()[i], ms[i]});
  return r;
}

}  // namespace scalehp
