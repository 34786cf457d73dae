//! A minimal ONNX writer (protobuf messages through prost) for randomly initialised test graphs.

use prost::Message;
use rand::{Rng, SeedableRng};

#[derive(Clone, PartialEq, Message)]
pub struct ModelProto {
    #[prost(int64, tag = "1")]
    pub ir_version: i64,
    #[prost(string, tag = "2")]
    pub producer_name: String,
    #[prost(message, optional, tag = "7")]
    pub graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    pub opset_import: Vec<OperatorSetIdProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    pub domain: String,
    #[prost(int64, tag = "2")]
    pub version: i64,
}

#[derive(Clone, PartialEq, Message)]
pub struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    pub name: String,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    pub input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    pub output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<AttributeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct AttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(int64, tag = "3")]
    pub i: i64,
    #[prost(int64, repeated, tag = "8")]
    pub ints: Vec<i64>,
    /// AttributeType: INT = 2, INTS = 7.
    #[prost(int32, tag = "20")]
    pub r#type: i32,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    /// DataType: FLOAT = 1.
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(float, repeated, tag = "4")]
    pub float_data: Vec<f32>,
    #[prost(string, tag = "8")]
    pub name: String,
}

#[derive(Clone, PartialEq, Message)]
pub struct ValueInfoProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, optional, tag = "2")]
    pub r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TypeProto {
    #[prost(message, optional, tag = "1")]
    pub tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    pub elem_type: i32,
    #[prost(message, optional, tag = "2")]
    pub shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    pub dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, Message)]
pub struct Dimension {
    #[prost(int64, optional, tag = "1")]
    pub dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    pub dim_param: Option<String>,
}

/// A dimension: a number, or a symbolic name.
pub enum Dim {
    Fixed(i64),
    Symbol(&'static str),
}

pub fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| match d {
            Dim::Fixed(v) => Dimension { dim_value: Some(*v), dim_param: None },
            Dim::Symbol(s) => Dimension { dim_value: None, dim_param: Some(s.to_string()) },
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto { tensor_type: Some(TensorTypeProto { elem_type: 1, shape: Some(TensorShapeProto { dim }) }) }),
    }
}

pub fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), ints: v.to_vec(), r#type: 7, ..Default::default() }
}

pub fn node(op: &str, inputs: &[&str], outputs: &[&str], attribute: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        name: format!("{op}_{}", outputs[0]),
        op_type: op.into(),
        attribute,
    }
}

pub fn random_tensor(name: &str, dims: &[i64], scale: f32, rng: &mut impl Rng) -> TensorProto {
    let n: i64 = dims.iter().product();
    TensorProto {
        dims: dims.to_vec(),
        data_type: 1,
        float_data: (0..n).map(|_| rng.random_range(-scale..scale)).collect(),
        name: name.into(),
    }
}

pub fn model(graph: GraphProto) -> Vec<u8> {
    ModelProto {
        ir_version: 8,
        producer_name: "semloc-tests".into(),
        graph: Some(graph),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 13 }],
    }
    .encode_to_vec()
}

fn image_input() -> ValueInfoProto {
    value_info("image", &[Dim::Fixed(1), Dim::Fixed(3), Dim::Symbol("H"), Dim::Symbol("W")])
}

/// SuperPoint's common export layout, randomly initialised: an 8x8 stride-8 convolution
/// to 65 cell logits (64 positions + dustbin) and another to a 256-d coarse descriptor map.
pub fn superpoint_like(seed: u64) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let conv = |w: &str, out: &str| node("Conv", &["image", w], &[out], vec![ints("kernel_shape", &[8, 8]), ints("strides", &[8, 8])]);
    model(GraphProto {
        name: "superpoint_like".into(),
        node: vec![conv("w_semi", "semi"), conv("w_desc", "desc")],
        initializer: vec![random_tensor("w_semi", &[65, 3, 8, 8], 1.0, &mut rng), random_tensor("w_desc", &[256, 3, 8, 8], 0.5, &mut rng)],
        input: vec![image_input()],
        output: vec![
            value_info("semi", &[Dim::Fixed(1), Dim::Fixed(65), Dim::Symbol("Hc"), Dim::Symbol("Wc")]),
            value_info("desc", &[Dim::Fixed(1), Dim::Fixed(256), Dim::Symbol("Hc"), Dim::Symbol("Wc")]),
        ],
    })
}

/// A global descriptor network, randomly initialised: 3x3 conv to `dim` channels, ReLU,
/// global average pooling, flatten to [1, dim].
pub fn global_descriptor_like(seed: u64, dim: i64) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    model(GraphProto {
        name: "global_like".into(),
        node: vec![
            node("Conv", &["image", "w"], &["features"], vec![ints("kernel_shape", &[3, 3]), ints("pads", &[1, 1, 1, 1])]),
            node("Relu", &["features"], &["relu"], vec![]),
            node("GlobalAveragePool", &["relu"], &["pooled"], vec![]),
            node("Flatten", &["pooled"], &["descriptor"], vec![]),
        ],
        initializer: vec![random_tensor("w", &[dim, 3, 3, 3], 1.0, &mut rng)],
        input: vec![image_input()],
        output: vec![value_info("descriptor", &[Dim::Fixed(1), Dim::Fixed(dim)])],
    })
}
