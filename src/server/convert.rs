//! Wire conversions, both ways, in one module: a gRPC request → proto3 JSON for the one input
//! path ([`request_json`]; the proto's field names are the REST names), and a computed result
//! → its JSON document parts (each encoded once per result and shared by every cache hit)
//! and its proto message with the included parts, per answer ([`Computed`]).

use std::sync::{Arc, OnceLock};

use bytes::Bytes;
use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
use serde_json::Value;

use super::errors::ServiceError;
use super::proto;
use super::service::{AnswerCharge, Include, Output};
use crate::cache::{Digest, Weighted};
use crate::error::{Error, FieldPath};
use crate::solution::{Evaluation, Excursion, Path, Solution, Timings, TrackView};

// ---- proto → the input path ---------------------------------------------------------------

fn descriptors() -> Option<&'static DescriptorPool> {
    static POOL: OnceLock<Option<DescriptorPool>> = OnceLock::new();
    POOL.get_or_init(|| DescriptorPool::decode(proto::FILE_DESCRIPTOR_SET).ok())
        .as_ref()
}

/// `message` (of the proto type `full_name`) as its proto3 JSON value: the REST request of
/// the same content, for [`super::input`]. Fields without presence are printed even when zero
/// (a track point at x = 0 is still a point); unset optional fields and messages are absent.
pub fn request_json<M: Message>(message: &M, full_name: &str) -> Result<Value, ServiceError> {
    let internal = |why: String| {
        tracing::error!(
            message = full_name,
            why,
            "cannot print a gRPC request as JSON"
        );
        ServiceError::Internal
    };
    let descriptor = descriptors()
        .and_then(|pool| pool.get_message_by_name(full_name))
        .ok_or_else(|| internal("no descriptor".into()))?;
    let dynamic = DynamicMessage::decode(descriptor.clone(), message.encode_to_vec().as_slice())
        .map_err(|e| internal(e.to_string()))?;
    // JSON has no NaN or infinity: a gRPC double that is one is refused here, by its REST
    // path, as every other non-finite input is (proto3 JSON would print it as a string, and
    // cannot print it at all inside a `google.protobuf.Value`)
    if let Some((field, value)) = non_finite(&dynamic, FieldPath::default()) {
        return Err(ServiceError::Core(Error::not_finite(field, value)));
    }
    let mut json = dynamic
        .serialize_with_options(
            serde_json::value::Serializer,
            &SerializeOptions::new().skip_default_fields(false),
        )
        .map_err(|e| internal(e.to_string()))?;
    wire_enums(&descriptor, &mut json);
    Ok(json)
}

/// The first double of `message` (depth first, in field order; a map's entries by key) that
/// is NaN or infinite, with its path as the REST document names it: the proto's JSON names,
/// and a `google.protobuf.ListValue` or `Value` as the JSON list or number it stands for
/// (`spline.control_points[2][0]`).
fn non_finite(message: &DynamicMessage, at: FieldPath) -> Option<(FieldPath, f64)> {
    use prost_reflect::{MapKey, ReflectMessage, Value as Proto};
    fn value(v: &Proto, at: FieldPath) -> Option<(FieldPath, f64)> {
        match v {
            Proto::F64(x) if !x.is_finite() => Some((at, *x)),
            Proto::List(items) => items
                .iter()
                .enumerate()
                .find_map(|(i, item)| value(item, at.clone().index(i))),
            Proto::Map(entries) => {
                let mut keyed: Vec<(String, &Proto)> = entries
                    .iter()
                    .map(|(k, v)| {
                        let key = match k {
                            MapKey::String(s) => s.clone(),
                            MapKey::Bool(b) => b.to_string(),
                            MapKey::I32(n) => n.to_string(),
                            MapKey::I64(n) => n.to_string(),
                            MapKey::U32(n) => n.to_string(),
                            MapKey::U64(n) => n.to_string(),
                        };
                        (key, v)
                    })
                    .collect();
                keyed.sort_by(|a, b| a.0.cmp(&b.0));
                keyed
                    .into_iter()
                    .find_map(|(k, v)| value(v, at.clone().key(&k)))
            }
            Proto::Message(m) => non_finite(m, at),
            _ => None,
        }
    }
    let transparent = matches!(
        message.descriptor().full_name(),
        "google.protobuf.Value" | "google.protobuf.ListValue" | "google.protobuf.Struct"
    );
    message.fields().find_map(|(field, v)| {
        let here = if transparent {
            at.clone()
        } else {
            at.clone().key(field.json_name())
        };
        value(v, here)
    })
}

/// Proto enum values as the REST document spells them: `OBJECTIVE_LAP_TIME` of enum
/// `Objective` is `"lap_time"`; the zero value (`…_UNSPECIFIED`) is the field left out, so
/// the default applies. Recurses into messages and lists.
fn wire_enums(descriptor: &prost_reflect::MessageDescriptor, json: &mut Value) {
    use prost_reflect::Kind;
    let Value::Object(map) = json else { return };
    for field in descriptor.fields() {
        let Some(value) = map.get_mut(field.json_name()) else {
            continue;
        };
        match field.kind() {
            Kind::Enum(e) => {
                let prefix = format!("{}_", screaming(e.name()));
                let wire = |v: &Value| match v.as_str() {
                    Some(name) if name.strip_prefix(&prefix) == Some("UNSPECIFIED") => None,
                    Some(name) => Some(Value::String(
                        name.strip_prefix(&prefix).unwrap_or(name).to_lowercase(),
                    )),
                    None => Some(v.clone()),
                };
                match wire(value) {
                    Some(v) => *value = v,
                    None => {
                        map.remove(field.json_name());
                    }
                }
            }
            Kind::Message(m) => match value {
                Value::Array(items) => items.iter_mut().for_each(|i| wire_enums(&m, i)),
                other => wire_enums(&m, other),
            },
            _ => {}
        }
    }
}

/// `LapTime` → `LAP_TIME`.
fn screaming(name: &str) -> String {
    let mut out = String::new();
    for (i, c) in name.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

// ---- a result → both encodings ------------------------------------------------------------

fn encode<T: serde::Serialize + ?Sized>(value: &T) -> Bytes {
    Bytes::from(serde_json::to_vec(value).unwrap_or_else(|_| b"null".to_vec()))
}

/// The top-level members of `value`'s serde form, a struct, in its order: each name (serde's
/// own, so no list of them is kept here) with its compact JSON bytes when `want` accepts it.
/// Members serde skips (`skip`, `skip_serializing_if`) are absent; a value that is not a
/// struct has none.
fn members<T: serde::Serialize>(
    value: &T,
    want: &dyn Fn(&str) -> bool,
) -> Vec<(&'static str, Option<Bytes>)> {
    value
        .serialize(Members {
            want,
            out: Vec::new(),
        })
        .unwrap_or_default()
}

/// The serializer behind [`members`]: a struct's fields, nothing else.
struct Members<'w> {
    want: &'w dyn Fn(&str) -> bool,
    out: Vec<(&'static str, Option<Bytes>)>,
}

#[derive(Debug)]
struct NotAStruct;

impl std::fmt::Display for NotAStruct {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("not a struct")
    }
}

impl std::error::Error for NotAStruct {}

impl serde::ser::Error for NotAStruct {
    fn custom<T: std::fmt::Display>(_: T) -> Self {
        NotAStruct
    }
}

macro_rules! not_a_struct {
    ($($name:ident($($arg:ty),*)),* $(,)?) => {
        $(fn $name(self, $(_: $arg),*) -> std::result::Result<Self::Ok, NotAStruct> {
            Err(NotAStruct)
        })*
    };
}

impl<'w> serde::Serializer for Members<'w> {
    type Ok = Vec<(&'static str, Option<Bytes>)>;
    type Error = NotAStruct;
    type SerializeSeq = serde::ser::Impossible<Self::Ok, NotAStruct>;
    type SerializeTuple = serde::ser::Impossible<Self::Ok, NotAStruct>;
    type SerializeTupleStruct = serde::ser::Impossible<Self::Ok, NotAStruct>;
    type SerializeTupleVariant = serde::ser::Impossible<Self::Ok, NotAStruct>;
    type SerializeMap = serde::ser::Impossible<Self::Ok, NotAStruct>;
    type SerializeStruct = Self;
    type SerializeStructVariant = serde::ser::Impossible<Self::Ok, NotAStruct>;

    not_a_struct!(
        serialize_bool(bool),
        serialize_i8(i8),
        serialize_i16(i16),
        serialize_i32(i32),
        serialize_i64(i64),
        serialize_u8(u8),
        serialize_u16(u16),
        serialize_u32(u32),
        serialize_u64(u64),
        serialize_f32(f32),
        serialize_f64(f64),
        serialize_char(char),
        serialize_str(&str),
        serialize_bytes(&[u8]),
        serialize_none(),
        serialize_unit(),
        serialize_unit_struct(&'static str),
        serialize_unit_variant(&'static str, u32, &'static str),
    );

    fn serialize_some<T: serde::Serialize + ?Sized>(self, _: &T) -> Result<Self::Ok, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_newtype_struct<T: serde::Serialize + ?Sized>(
        self,
        _: &'static str,
        _: &T,
    ) -> Result<Self::Ok, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_newtype_variant<T: serde::Serialize + ?Sized>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &T,
    ) -> Result<Self::Ok, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_tuple_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleStruct, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, NotAStruct> {
        Err(NotAStruct)
    }
    fn serialize_struct(
        self,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStruct, NotAStruct> {
        Ok(self)
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, NotAStruct> {
        Err(NotAStruct)
    }
}

impl serde::ser::SerializeStruct for Members<'_> {
    type Ok = Vec<(&'static str, Option<Bytes>)>;
    type Error = NotAStruct;

    fn serialize_field<T: serde::Serialize + ?Sized>(
        &mut self,
        key: &'static str,
        value: &T,
    ) -> Result<(), NotAStruct> {
        let bytes = (self.want)(key).then(|| encode(value));
        self.out.push((key, bytes));
        Ok(())
    }

    fn end(self) -> Result<Self::Ok, NotAStruct> {
        Ok(self.out)
    }
}

/// Every document part of `output` (and `track`), in name order, with its JSON bytes when
/// `want` accepts it: what a document holds besides its `track_hash`.
fn parts_of(
    output: &Output,
    track: Option<&TrackView>,
    want: &dyn Fn(&str) -> bool,
) -> Vec<(&'static str, Option<Bytes>)> {
    let mut parts = match output {
        Output::Optimize(s) => {
            let mut m = members(&**s, want);
            // the parts only sent on request (not in the CLI's document)
            m.push((
                "reference_path",
                want("reference_path").then(|| encode(&s.reference_path)),
            ));
            m
        }
        Output::Evaluate(e) => members(&**e, want),
    };
    if let Some(t) = track {
        parts.push(("track", want("track").then(|| encode(t))));
    }
    parts.sort_by(|a, b| a.0.cmp(b.0));
    parts
}

/// The JSON bytes of the document parts of `output` (and `track`) that `want` accepts, in
/// name order.
pub(crate) fn json_parts(
    output: &Output,
    track: Option<&TrackView>,
    want: &dyn Fn(&str) -> bool,
) -> Vec<(&'static str, Bytes)> {
    parts_of(output, track, want)
        .into_iter()
        .filter_map(|(k, v)| v.map(|v| (k, v)))
        .collect()
}

/// `{"track_hash": …, "<part>": …}` of `parts` (name order, each as its [`segments`]),
/// compact, as the chunks it is made of: the text between the parts, and the parts' segments
/// themselves, shared (a clone of a `Bytes` is a reference to the same memory). An answer
/// sent as these chunks holds no copy of the result's large parts, however many answers of
/// one result are in flight.
pub(crate) fn document_chunks(track_hash: &str, parts: &[(&str, &[Bytes])]) -> Vec<Bytes> {
    let mut chunks = Vec::with_capacity(2 * parts.len() + 1);
    let mut glue = b"{\"track_hash\":".to_vec();
    glue.extend_from_slice(&encode(track_hash));
    for (name, segments) in parts {
        glue.push(b',');
        glue.extend_from_slice(&encode(*name));
        glue.push(b':');
        chunks.push(Bytes::from(std::mem::take(&mut glue)));
        chunks.extend(segments.iter().cloned());
    }
    glue.push(b'}');
    chunks.push(Bytes::from(glue));
    chunks
}

/// Bytes of one segment of a stored part ([`segments`]).
pub(crate) const SEGMENT: usize = 64 * 1024;

/// `bytes` as buffers of their own of at most [`SEGMENT`] bytes each (one copy, made once
/// per part of a result). A connection that has taken all of an answer but the last of it
/// holds only the buffers of what it has not written yet (hyper's write buffer, ~400 KB),
/// not a whole part of tens of megabytes whose answer's charge is gone.
pub(crate) fn segments(bytes: Bytes) -> Vec<Bytes> {
    if bytes.len() <= SEGMENT {
        return vec![bytes];
    }
    bytes.chunks(SEGMENT).map(Bytes::copy_from_slice).collect()
}

/// The chunks one after another, in one buffer.
pub(crate) fn concat(chunks: &[Bytes]) -> Bytes {
    let mut out = Vec::with_capacity(chunks.iter().map(Bytes::len).sum());
    chunks.iter().for_each(|c| out.extend_from_slice(c));
    Bytes::from(out)
}

/// A computed result, shared (in an `Arc`) by every hit. Each JSON part is encoded the first
/// time an answer includes it and kept, so a hit returns exactly the bytes of the miss for
/// the same `include`, and an answer with a few parts never pays for the large ones. A proto
/// message is made per gRPC answer from the core value, with only the included parts (a copy
/// of their columns, no formatting), so a REST-only result never holds one.
#[derive(Debug)]
pub struct Computed {
    key: Digest,
    track_hash: String,
    output: Output,
    track: Option<Arc<TrackView>>,
    json_parts: Vec<Part>,
    /// The line as TUM CSV ([`segments`]), written the first time an answer asks for it
    /// (`None`: it could not be written).
    csv: OnceLock<Option<Vec<Bytes>>>,
    /// The charge of the REST answers sending the CSV now.
    csv_sending: Sending,
    weight: usize,
}

/// One JSON part of a [`Computed`]: its name, its bytes once encoded ([`segments`]), and the
/// `--max-answer-mb` charge of the REST answers sending it now.
#[derive(Debug)]
struct Part {
    name: &'static str,
    bytes: OnceLock<Vec<Bytes>>,
    sending: Sending,
}

/// The `--max-answer-mb` charge of a stored part's bytes, shared by the REST answers sending
/// them now (they share the bytes) and gone with the last of them.
#[derive(Debug, Default)]
struct Sending(std::sync::Mutex<std::sync::Weak<tokio::sync::OwnedSemaphorePermit>>);

impl Sending {
    fn lock(
        &self,
    ) -> std::sync::MutexGuard<'_, std::sync::Weak<tokio::sync::OwnedSemaphorePermit>> {
        self.0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// The charges that hold `parts` (each a part's bytes and its [`Sending`]) for one answer:
/// those the answers sending a part now hold, and for the others one new charge of their
/// bytes together, made by `charge` (so an answer larger than the whole budget still goes
/// when nothing else is in flight) and shared from then on by the answers of any of them.
/// The parts' locks are taken in the order given, the same for every answer of a result.
fn charge_parts(
    parts: &[(&[Bytes], &Sending)],
    charge: &dyn Fn(usize) -> Result<AnswerCharge, ServiceError>,
) -> Result<Vec<AnswerCharge>, ServiceError> {
    let mut slots: Vec<_> = parts.iter().map(|(_, sending)| sending.lock()).collect();
    let mut charges = Vec::with_capacity(parts.len());
    let mut unheld = 0;
    for ((bytes, _), slot) in parts.iter().zip(&slots) {
        match AnswerCharge::upgrade(slot) {
            Some(held) => charges.push(held),
            None => unheld += bytes.iter().map(Bytes::len).sum::<usize>(),
        }
    }
    if charges.len() < parts.len() {
        let held = charge(unheld)?;
        for slot in &mut slots {
            if AnswerCharge::upgrade(slot).is_none() {
                **slot = held.downgrade();
            }
        }
        charges.push(held);
    }
    Ok(charges)
}

/// The line of a result: an optimization's path or an evaluation's.
fn path_of(output: &Output) -> &crate::solution::Path {
    match output {
        Output::Optimize(s) => &s.path,
        Output::Evaluate(e) => &e.path,
    }
}

/// JSON bytes per number of a result, about (a column's number is ~18 characters and a
/// comma); a cached result is weighed as if every part were encoded.
const JSON_BYTES_PER_NUMBER: usize = 19;

impl Computed {
    /// `track` (an optimization's checked track, shared by the results on one line stage) is
    /// the `track` part.
    /// `key`: the result cache's key of the computation.
    pub(crate) fn new(
        key: Digest,
        track_hash: String,
        output: Output,
        track: Option<Arc<TrackView>>,
    ) -> Computed {
        let names: Vec<&'static str> = parts_of(&output, track.as_deref(), &|_| false)
            .into_iter()
            .map(|(k, _)| k)
            .collect();
        let numbers = match &output {
            Output::Optimize(s) => s.numbers(),
            Output::Evaluate(e) => e.numbers(),
        } + track.as_deref().map_or(0, TrackView::numbers);
        // the core value (8 bytes a number), every JSON part once encoded, and the CSV
        let csv_numbers = path_of(&output).numbers();
        let weight =
            numbers * (8 + JSON_BYTES_PER_NUMBER) + csv_numbers * JSON_BYTES_PER_NUMBER + 512;
        Computed {
            key,
            track_hash,
            output,
            track,
            json_parts: names
                .into_iter()
                .map(|name| Part {
                    name,
                    bytes: OnceLock::new(),
                    sending: Sending::default(),
                })
                .collect(),
            csv: OnceLock::new(),
            csv_sending: Sending::default(),
            weight,
        }
    }

    /// The result cache's key of the computation.
    pub fn key(&self) -> Digest {
        self.key
    }

    /// blake3 of the checked track (or, for an evaluation without a track, of the line), hex.
    pub fn track_hash(&self) -> &str {
        &self.track_hash
    }

    /// The core result.
    pub fn output(&self) -> &Output {
        &self.output
    }

    /// The line (an optimization's or an evaluation's path) as TUM CSV, written once and
    /// shared by every answer, as segments of at most 64 KiB; `None` (logged once) when it
    /// cannot be written.
    pub fn csv(&self) -> Option<Vec<Bytes>> {
        self.csv
            .get_or_init(|| match path_of(&self.output).tum_csv() {
                Ok(csv) => Some(segments(Bytes::from(csv))),
                Err(why) => {
                    tracing::error!(why, "cannot write a result's path as CSV");
                    None
                }
            })
            .clone()
    }

    /// The JSON result document: `track_hash` and the included parts, compact.
    pub fn json(&self, include: &Include) -> Bytes {
        concat(&self.json_chunks(include))
    }

    /// [`Computed::json`] as its chunks (the text between the parts, and the parts, shared):
    /// what an answer sends, so that the answers in flight share the result's parts instead
    /// of holding a copy each.
    pub fn json_chunks(&self, include: &Include) -> Vec<Bytes> {
        let parts: Vec<(&str, &[Bytes])> = self
            .included(include)
            .map(|(part, bytes)| (part.name, bytes))
            .collect();
        document_chunks(&self.track_hash, &parts)
    }

    /// The included parts with their bytes, each encoded the first time it is asked for.
    fn included<'a>(
        &'a self,
        include: &'a Include,
    ) -> impl Iterator<Item = (&'a Part, &'a [Bytes])> {
        self.json_parts
            .iter()
            .filter(|part| include.wants(part.name))
            .map(|part| {
                let bytes = part.bytes.get_or_init(|| {
                    segments(
                        json_parts(&self.output, self.track.as_deref(), &|k| k == part.name)
                            .pop()
                            .map(|(_, b)| b)
                            .unwrap_or_else(|| Bytes::from_static(b"null")),
                    )
                });
                (part, bytes.as_slice())
            })
    }

    /// A REST answer of the included parts: [`Computed::json_chunks`] and the charges that
    /// hold them ([`charge_parts`]): each part is charged its bytes once, shared by the
    /// answers sending it now, so an answer of a few parts is charged only their bytes.
    pub(crate) fn json_answer(
        &self,
        include: &Include,
        charge: &dyn Fn(usize) -> Result<AnswerCharge, ServiceError>,
    ) -> Result<(Vec<Bytes>, Vec<AnswerCharge>), ServiceError> {
        let included: Vec<(&Part, &[Bytes])> = self.included(include).collect();
        let sending: Vec<(&[Bytes], &Sending)> = included
            .iter()
            .map(|&(part, bytes)| (bytes, &part.sending))
            .collect();
        let charges = charge_parts(&sending, charge)?;
        let parts: Vec<(&str, &[Bytes])> = included
            .iter()
            .map(|&(part, bytes)| (part.name, bytes))
            .collect();
        Ok((document_chunks(&self.track_hash, &parts), charges))
    }

    /// A REST answer of the line as TUM CSV ([`Computed::csv`]) and the charge that holds
    /// it, shared as [`Computed::json_answer`]'s; `None` when it cannot be written.
    pub(crate) fn csv_answer(
        &self,
        charge: &dyn Fn(usize) -> Result<AnswerCharge, ServiceError>,
    ) -> Result<Option<(Vec<Bytes>, AnswerCharge)>, ServiceError> {
        let Some(csv) = self.csv() else {
            return Ok(None);
        };
        let mut held = charge_parts(&[(&csv, &self.csv_sending)], charge)?;
        Ok(Some((csv, held.remove(0))))
    }

    /// The gRPC `OptimizeResponse` with only the included parts set.
    pub fn optimize_proto(&self, include: &Include) -> Option<proto::OptimizeResponse> {
        let Output::Optimize(s) = &self.output else {
            return None;
        };
        Some(optimize_response(
            s,
            self.track.as_deref(),
            &self.track_hash,
            include,
        ))
    }

    /// The gRPC `EvaluateResponse` with only the included parts set.
    pub fn evaluate_proto(&self, include: &Include) -> Option<proto::EvaluateResponse> {
        let Output::Evaluate(e) = &self.output else {
            return None;
        };
        Some(evaluate_response(e, &self.track_hash, include))
    }
}

// ---- a sweep's variant → both encodings ---------------------------------------------------

/// A variant's vehicle as the proto message, through its JSON form (the proto's field names
/// are the schema's), so no field is listed here.
pub fn vehicle_proto(params: &crate::vehicle::VehicleParams) -> Option<proto::Vehicle> {
    let descriptor = descriptors()?.get_message_by_name("raceline.v1.Vehicle")?;
    let json = serde_json::to_value(params).ok()?;
    let dynamic = DynamicMessage::deserialize(descriptor, json).ok()?;
    dynamic.transcode_to::<proto::Vehicle>().ok()
}

/// One line of a REST sweep, the proto3 JSON of a `SweepResponse`:
/// `{"index":…,"vehicle":{…},"result":{document}}` with the included parts, or
/// `{…,"error":<error>}` (`error`: the error document's inner object), and a newline.
pub fn sweep_line(
    index: usize,
    params: &crate::vehicle::VehicleParams,
    result: std::result::Result<Solution, Value>,
    track_hash: &str,
    include: &Include,
) -> Bytes {
    let mut out = Vec::with_capacity(512);
    out.extend_from_slice(b"{\"index\":");
    out.extend_from_slice(index.to_string().as_bytes());
    out.extend_from_slice(b",\"vehicle\":");
    out.extend_from_slice(&encode(params));
    match result {
        Ok(solution) => {
            let output = Output::Optimize(Box::new(solution));
            let parts = json_parts(&output, None, &|k| include.wants(k));
            let parts: Vec<(&str, &[Bytes])> = parts
                .iter()
                .map(|(k, v)| (*k, std::slice::from_ref(v)))
                .collect();
            out.extend_from_slice(b",\"result\":");
            for chunk in document_chunks(track_hash, &parts) {
                out.extend_from_slice(&chunk);
            }
        }
        Err(error) => {
            out.extend_from_slice(b",\"error\":");
            out.extend_from_slice(&encode(&error));
        }
    }
    out.extend_from_slice(b"}\n");
    Bytes::from(out)
}

/// A sweep's variant as its gRPC message (`error`: code, message, field).
pub fn sweep_message(
    index: usize,
    params: &crate::vehicle::VehicleParams,
    result: std::result::Result<Solution, proto::SweepError>,
    track_hash: &str,
    include: &Include,
) -> proto::SweepResponse {
    let (result, error) = match result {
        Ok(s) => {
            let m = optimize_response(&s, None, track_hash, include);
            (Some(m), None)
        }
        Err(e) => (None, Some(e)),
    };
    proto::SweepResponse {
        index: index as u32,
        vehicle: vehicle_proto(params),
        result,
        error,
    }
}

/// A REST sweep's line.
impl Weighted for Bytes {
    fn weight_bytes(&self) -> usize {
        self.len()
    }
}

/// A gRPC sweep's answer.
impl Weighted for proto::SweepResponse {
    fn weight_bytes(&self) -> usize {
        self.encoded_len()
    }
}

impl Weighted for Computed {
    fn weight_bytes(&self) -> usize {
        self.weight
    }
}

fn path(p: &Path) -> proto::Path {
    proto::Path {
        s_m: p.s_m.clone(),
        x_m: p.x_m.clone(),
        y_m: p.y_m.clone(),
        psi_rad: p.psi_rad.clone(),
        kappa_radpm: p.kappa_radpm.clone(),
        vx_mps: p.vx_mps.clone(),
        ax_mps2: p.ax_mps2.clone(),
        n_m: p.n_m.clone(),
    }
}

fn metrics(m: &crate::metrics::Metrics) -> proto::Metrics {
    proto::Metrics {
        lap_time_s: m.lap_time_s,
        length_m: m.length_m,
        avg_speed_mps: m.avg_speed_mps,
        max_speed_mps: m.max_speed_mps,
        min_speed_mps: m.min_speed_mps,
        max_lat_accel_mps2: m.max_lat_accel_mps2,
        max_accel_mps2: m.max_accel_mps2,
        max_brake_mps2: m.max_brake_mps2,
        kappa_sq_integral: m.kappa_sq_integral,
        max_abs_kappa_radpm: m.max_abs_kappa_radpm,
    }
}

fn timings(t: &Timings) -> proto::Timings {
    proto::Timings {
        fit: t.fit,
        qp: t.qp,
        qss: t.qss,
        total: t.total,
    }
}

fn number(x: f64) -> prost_types::Value {
    prost_types::Value {
        kind: Some(prost_types::value::Kind::NumberValue(x)),
    }
}

/// The solver report, its status as the proto enum (the one conversion of
/// [`SolverStatus`](crate::solution::SolverStatus): exhaustive, no `_` arm).
fn solver_report(r: &crate::solution::SolverReport) -> proto::SolverReport {
    use crate::solution::SolverStatus;
    let status = match r.status {
        SolverStatus::Converged => proto::SolverStatus::Converged,
        SolverStatus::NoDescent => proto::SolverStatus::NoDescent,
        SolverStatus::StalledRepair { .. } => proto::SolverStatus::StalledRepair,
        SolverStatus::RepairUnfinished { .. } => proto::SolverStatus::RepairUnfinished,
        SolverStatus::MaxIterations => proto::SolverStatus::MaxIterations,
    };
    proto::SolverReport {
        status: status as i32,
        excess_m: r.status.excess_m(),
        qp_count: r.qp_count as u32,
        qp_fallbacks: r.qp_fallbacks as u32,
        iterations: r.iterations as u32,
        variables: r.variables as u32,
        constraints: r.constraints as u32,
        candidate_constraints: r.candidate_constraints as u32,
        objective_history: r.objective_history.clone(),
        qp_solve_ms: r.qp_solve_ms.clone(),
        objective: objective(r.objective) as i32,
        lap_time_history_s: r.lap_time_history_s.clone(),
        reused: r.reused.clone(),
        lap_time_starts: r.lap_time_starts.iter().map(lap_time_start).collect(),
        lap_time_refine: r.lap_time_refine.as_ref().map(lap_time_start),
        lap_time_starts_left_out: r
            .lap_time_starts_left_out
            .iter()
            .map(left_out_start)
            .collect(),
        lap_time_refine_left_out: r.lap_time_refine_left_out.as_ref().map(left_out_start),
    }
}

/// The proto message of a lap-time start (or refinement) left out.
fn left_out_start(l: &crate::solution::LeftOutStart) -> proto::LeftOutStart {
    proto::LeftOutStart {
        control_points: l.control_points as u32,
        error: l.error.clone(),
        message: l.message.clone(),
    }
}

/// The proto message of a lap-time start (or refinement).
fn lap_time_start(s: &crate::solution::LapTimeStart) -> proto::LapTimeStart {
    proto::LapTimeStart {
        control_points: s.control_points as u32,
        lap_time_s: s.lap_time_s,
        fine_lap_time_s: s.fine_lap_time_s,
        max_track_limit_violation_m: s.max_track_limit_violation_m,
        qp_count: s.qp_count as u32,
        chosen: s.chosen,
    }
}

/// The proto enum of an objective (exhaustive: a new one fails to compile here).
fn objective(o: crate::options::Objective) -> proto::Objective {
    use crate::options::Objective;
    match o {
        Objective::Curvature => proto::Objective::Curvature,
        Objective::LapTime => proto::Objective::LapTime,
    }
}

fn points(xy: &[[f64; 2]]) -> Vec<prost_types::ListValue> {
    xy.iter()
        .map(|[x, y]| prost_types::ListValue {
            values: vec![number(*x), number(*y)],
        })
        .collect()
}

fn excursions(list: &[Excursion]) -> Vec<proto::Excursion> {
    list.iter()
        .map(|e| proto::Excursion {
            s_start_m: e.s_start_m,
            s_end_m: e.s_end_m,
            max_excess_m: e.max_excess_m,
        })
        .collect()
}

/// A track point on the wire: the same four fields.
impl From<&crate::track::TrackPoint> for proto::TrackPoint {
    fn from(p: &crate::track::TrackPoint) -> Self {
        proto::TrackPoint {
            x_m: p.x_m,
            y_m: p.y_m,
            w_tr_right_m: p.w_tr_right_m,
            w_tr_left_m: p.w_tr_left_m,
        }
    }
}

fn track_view(t: &TrackView) -> proto::TrackView {
    proto::TrackView {
        closed: t.closed,
        points: t.points.iter().map(proto::TrackPoint::from).collect(),
        left_edge: points(&t.left_edge),
        right_edge: points(&t.right_edge),
    }
}

/// The `OptimizeResponse` of a solution with the parts `include` names (`track`: the
/// checked track's view).
pub fn optimize_response(
    s: &Solution,
    track: Option<&TrackView>,
    track_hash: &str,
    include: &Include,
) -> proto::OptimizeResponse {
    let want = |name: &str| include.wants(name);
    proto::OptimizeResponse {
        track_hash: track_hash.to_string(),
        spline: want("spline").then(|| proto::Spline {
            degree: s.spline.degree as u32,
            periodic: s.spline.periodic,
            knots: s.spline.knots.clone(),
            control_points: points(&s.spline.control_points),
        }),
        path: want("path").then(|| path(&s.path)),
        metrics: want("metrics").then(|| metrics(&s.metrics)),
        reference: want("reference").then(|| proto::Reference {
            metrics: Some(metrics(&s.reference.metrics)),
        }),
        solver: want("solver").then(|| solver_report(&s.solver)),
        timings_ms: want("timings_ms").then(|| timings(&s.timings_ms)),
        max_track_limit_violation_m: want("max_track_limit_violation_m")
            .then_some(s.max_track_limit_violation_m),
        min_edge_distance_m: want("min_edge_distance_m").then_some(s.min_edge_distance_m),
        max_custom_limit_violation_m: s
            .max_custom_limit_violation_m
            .filter(|_| want("max_custom_limit_violation_m")),
        reference_path: want("reference_path").then(|| path(&s.reference_path)),
        track: track.filter(|_| want("track")).map(track_view),
        track_limit_excursions: if want("track_limit_excursions") {
            excursions(&s.track_limit_excursions)
        } else {
            Vec::new()
        },
    }
}

/// The `EvaluateResponse` of an evaluation with the parts `include` names.
pub fn evaluate_response(
    e: &Evaluation,
    track_hash: &str,
    include: &Include,
) -> proto::EvaluateResponse {
    let want = |name: &str| include.wants(name);
    proto::EvaluateResponse {
        track_hash: track_hash.to_string(),
        path: want("path").then(|| path(&e.path)),
        metrics: want("metrics").then(|| metrics(&e.metrics)),
        timings_ms: want("timings_ms").then(|| timings(&e.timings_ms)),
        max_track_limit_violation_m: e
            .max_track_limit_violation_m
            .filter(|_| want("max_track_limit_violation_m")),
        min_edge_distance_m: e
            .min_edge_distance_m
            .filter(|_| want("min_edge_distance_m")),
        track_limit_excursions: if want("track_limit_excursions") {
            excursions(&e.track_limit_excursions)
        } else {
            Vec::new()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_part_is_stored_as_segments_of_their_own_that_make_it_up() {
        let part = Bytes::from((0..(5 * SEGMENT / 2)).map(|i| i as u8).collect::<Vec<u8>>());
        let stored = segments(part.clone());
        assert_eq!(stored.len(), 3);
        assert!(stored.iter().all(|s| s.len() <= SEGMENT));
        assert_eq!(concat(&stored), part);
        // none points into the part's buffer: holding the last keeps no more than itself
        let whole = part.as_ptr_range();
        assert!(stored.iter().all(|s| !whole.contains(&s.as_ptr())));
        let small = Bytes::from_static(b"[1,2,3]");
        assert_eq!(segments(small.clone()), vec![small]);
    }
}
