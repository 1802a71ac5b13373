#pragma once
// A graph of tensors and op nodes, built once (by the model code) and run by
// either backend. Tensors have names, so any of them can be read back from
// either backend and two runs compared tensor by tensor.
//
//   Graph g;
//   TensorId x = g.input("x", {300, 256});
//   TensorId w = g.weight("fc1.weight", W), b = g.weight("fc1.bias", B);
//   TensorId h = g.add1("linear", {x, w, b}, {{"act", "relu"}}, "fc1");
//   g.keep(h);                      // a graph output: never overwritten
#include <string>
#include <unordered_map>
#include <vector>

#include "op.h"
#include "tensor.h"

namespace scalehp {

using TensorId = int;
constexpr TensorId kNoTensor = -1;  // an absent optional input

struct GraphTensor {
  enum Kind { Input, Weight, Intermediate };
  std::string name;
  Shape shape;
  DType dtype = DType::F32;
  Kind kind = Intermediate;
  int producer = -1;  // node index
  bool kept = false;  // graph output: lives to the end of the run
  HostTensor value;   // weights only
};

struct GraphNode {
  std::string name;
  const OpDef* op = nullptr;
  std::vector<TensorId> inputs;  // kNoTensor for absent optional inputs
  std::vector<TensorId> outputs;
  Attrs attrs;  // resolved (defaults filled in)
};

class Graph {
 public:
  TensorId input(const std::string& name, Shape shape, DType dtype = DType::F32);
  TensorId weight(const std::string& name, HostTensor value);
  // Adds a node of op `op`. Its outputs are named `name` (one output) or
  // `name.<output>`; the default name is "<op>_<index>".
  std::vector<TensorId> add(const std::string& op, const std::vector<TensorId>& inputs,
                            const Attrs& attrs = {}, const std::string& name = "");
  TensorId add1(const std::string& op, const std::vector<TensorId>& inputs, const Attrs& attrs = {},
                const std::string& name = "");
  void keep(TensorId t);

  // Changes an input's shape and infers every shape again (backends re-plan
  // and re-record on their next run).
  void reshape_input(const std::string& name, Shape shape);

  const std::vector<GraphTensor>& tensors() const { return tensors_; }
  const std::vector<GraphNode>& nodes() const { return nodes_; }
  const GraphTensor& tensor(TensorId t) const { return tensors_.at(size_t(t)); }
  // The shapes of a node's inputs, an empty shape for an absent optional one
  // (what OpDef::infer, view, joins and scratch_bytes take).
  std::vector<Shape> input_shapes(const GraphNode& n) const;
  // OpDef::check_value of every node that reads tensor t, on its value: an InputError
  // "node NAME (OP): ..." for indices or level shapes the node's op would read out of range.
  void check_values(TensorId t, const HostTensor& value) const;
  // The tensor of that name, or an Error listing a few names.
  TensorId find(const std::string& name) const;
  bool has(const std::string& name) const { return by_name_.count(name) != 0; }
  // Incremented whenever shapes change.
  uint64_t version() const { return version_; }

 private:
  TensorId add_tensor(GraphTensor t);
  void infer_node(GraphNode& n);

  std::vector<GraphTensor> tensors_;
  std::vector<GraphNode> nodes_;
  std::unordered_map<std::string, TensorId> by_name_;
  uint64_t version_ = 0;
};

// What a backend does with a graph.
class Backend {
 public:
  virtual ~Backend() = default;
  // Sets a graph input; its shape must be the graph's (see reshape_input).
  virtual void set_input(const std::string& name, const HostTensor& value) = 0;
  virtual void run() = 0;
  // Any tensor by name after run(): input, weight or intermediate.
  virtual HostTensor read(const std::string& name) = 0;
};

}  // namespace scalehp
