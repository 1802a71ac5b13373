#include "graph.h"

#include "error.h"

namespace scalehp {

TensorId Graph::add_tensor(GraphTensor t) {
  if (t.name.empty()) throw Error("graph tensors need a name");
  if (by_name_.count(t.name)) throw Error("graph already has a tensor named '" + t.name + "'");
  TensorId id = TensorId(tensors_.size());
  by_name_[t.name] = id;
  tensors_.push_back(std::move(t));
  return id;
}

TensorId Graph::input(const std::string& name, Shape shape, DType dtype) {
  GraphTensor t;
  t.name = name;
  t.shape = std::move(shape);
  t.dtype = dtype;
  t.kind = GraphTensor::Input;
  return add_tensor(std::move(t));
}

TensorId Graph::weight(const std::string& name, HostTensor value) {
  GraphTensor t;
  t.name = name;
  t.shape = value.shape;
  t.dtype = value.dtype;
  t.kind = GraphTensor::Weight;
  t.value = std::move(value);
  return add_tensor(std::move(t));
}

std::vector<Shape> Graph::input_shapes(const GraphNode& n) const {
  std::vector<Shape> shapes;
  for (TensorId t : n.inputs) shapes.push_back(t == kNoTensor ? Shape{} : tensor(t).shape);
  return shapes;
}

void Graph::check_values(TensorId t, const HostTensor& value) const {
  for (const GraphNode& n : nodes_) {
    if (!n.op->check_value) continue;
    for (size_t i = 0; i < n.inputs.size(); ++i) {
      if (n.inputs[i] != t) continue;
      try {
        n.op->check_value(i, value, input_shapes(n), n.attrs);
      } catch (const InputError& e) {
        throw InputError("node " + n.name + " (" + n.op->name + "): " + e.what());
      }
    }
  }
}

void Graph::infer_node(GraphNode& n) {
  const std::vector<Shape> shapes = input_shapes(n);
  std::vector<DType> dtypes;
  for (TensorId t : n.inputs) dtypes.push_back(t == kNoTensor ? DType::F32 : tensor(t).dtype);
  for (size_t i = 0; i < n.inputs.size() && i < n.op->inputs.size(); ++i)
    if (n.inputs[i] == kNoTensor && !n.op->inputs[i].optional)
      throw InputError(n.name + ": required input " + n.op->inputs[i].name + " is missing");
  std::vector<Shape> out;
  try {
    out = infer_shapes(*n.op, shapes, dtypes, n.attrs);
  } catch (const InputError& e) {
    throw InputError("node " + n.name + ": " + e.what());
  }
  if (out.size() != n.op->outputs.size())
    throw Error(n.op->name + ": infer returned " + std::to_string(out.size()) + " shapes for " +
                std::to_string(n.op->outputs.size()) + " outputs");
  if (n.outputs.empty()) {
    for (size_t i = 0; i < out.size(); ++i) {
      GraphTensor t;
      t.name = out.size() == 1 ? n.name : n.name + "." + n.op->outputs[i];
      t.dtype = i < n.op->output_dtypes.size() ? n.op->output_dtypes[i] : DType::F32;
      t.producer = int(nodes_.size());
      n.outputs.push_back(add_tensor(std::move(t)));
    }
  }
  for (size_t i = 0; i < out.size(); ++i) tensors_[size_t(n.outputs[i])].shape = out[i];
  if (n.op->check_value)  // a weight's value is known now; an input's when it is set
    for (size_t i = 0; i < n.inputs.size(); ++i) {
      if (n.inputs[i] == kNoTensor || tensor(n.inputs[i]).kind != GraphTensor::Weight) continue;
      try {
        n.op->check_value(i, tensor(n.inputs[i]).value, shapes, n.attrs);
      } catch (const InputError& e) {
        throw InputError("node " + n.name + " (" + n.op->name + "): " + e.what());
      }
    }
}

std::vector<TensorId> Graph::add(const std::string& op, const std::vector<TensorId>& inputs,
                                 const Attrs& attrs, const std::string& name) {
  GraphNode n;
  n.op = &get_op(op);
  n.name = name.empty() ? op + "_" + std::to_string(nodes_.size()) : name;
  for (TensorId t : inputs)
    if (t != kNoTensor && (t < 0 || size_t(t) >= tensors_.size()))
      throw Error("node " + n.name + ": input tensor id " + std::to_string(t) + " is not in the graph");
  n.inputs = inputs;
  if (n.inputs.size() < n.op->inputs.size())
    n.inputs.resize(n.op->inputs.size(), kNoTensor);  // absent optionals
  n.attrs = resolve_attrs(*n.op, attrs);
  infer_node(n);
  nodes_.push_back(std::move(n));
  return nodes_.back().outputs;
}

TensorId Graph::add1(const std::string& op, const std::vector<TensorId>& inputs, const Attrs& attrs,
                     const std::string& name) {
  auto out = add(op, inputs, attrs, name);
  if (out.size() != 1)
    throw Error("op " + op + " has " + std::to_string(out.size()) + " outputs; use Graph::add");
  return out[0];
}

void Graph::keep(TensorId t) { tensors_.at(size_t(t)).kept = true; }

void Graph::reshape_input(const std::string& name, Shape shape) {
  TensorId id = find(name);
  if (tensors_[size_t(id)].kind != GraphTensor::Input)
    throw Error("tensor '" + name + "' is not a graph input");
  if (tensors_[size_t(id)].shape == shape) return;
  tensors_[size_t(id)].shape = std::move(shape);
  for (GraphNode& n : nodes_) infer_node(n);
  ++version_;
}

TensorId Graph::find(const std::string& name) const {
  auto it = by_name_.find(name);
  if (it != by_name_.end()) return it->second;
  std::string some;
  for (size_t i = 0; i < tensors_.size() && i < 8; ++i) some += (i ? ", " : "") + tensors_[i].name;
  throw Error("graph has no tensor named '" + name + "' (it has " + std::to_string(tensors_.size()) +
              " tensors: " + some + (tensors_.size() > 8 ? ", ..." : "") + ")");
}

}  // namespace scalehp
