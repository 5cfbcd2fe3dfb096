//! The protobuf schema of the EPIC-KITCHENS-100 hand-object detections (package
//! `model.detections` of epic-kitchens-100-hand-object-bboxes), as prost message types. Field
//! numbers and enum values are the release's; proto3 omits fields at their zero value, so a left
//! hand without contact carries neither `side` nor `state` on the wire.

/// All detections of one native frame.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Detections {
    #[prost(string, tag = "1")]
    pub video_id: String,
    /// 1-based native frame number.
    #[prost(int32, tag = "2")]
    pub frame_number: i32,
    #[prost(message, repeated, tag = "3")]
    pub hands: Vec<HandDetection>,
    #[prost(message, repeated, tag = "4")]
    pub objects: Vec<ObjectDetection>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct HandDetection {
    #[prost(message, optional, tag = "1")]
    pub bbox: Option<BBox>,
    #[prost(float, tag = "2")]
    pub score: f32,
    #[prost(enumeration = "HandState", tag = "3")]
    pub state: i32,
    /// From the hand centre to its object's centre, normalised like the boxes.
    #[prost(message, optional, tag = "4")]
    pub object_offset: Option<FloatVector>,
    #[prost(enumeration = "HandSide", tag = "5")]
    pub side: i32,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct ObjectDetection {
    #[prost(message, optional, tag = "1")]
    pub bbox: Option<BBox>,
    #[prost(float, tag = "2")]
    pub score: f32,
}

/// A box normalised to [0, 1] by image width and height.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct BBox {
    #[prost(float, tag = "1")]
    pub left: f32,
    #[prost(float, tag = "2")]
    pub top: f32,
    #[prost(float, tag = "3")]
    pub right: f32,
    #[prost(float, tag = "4")]
    pub bottom: f32,
}

impl BBox {
    pub fn center(&self) -> (f32, f32) {
        (
            (self.left + self.right) / 2.0,
            (self.top + self.bottom) / 2.0,
        )
    }
}

#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct FloatVector {
    #[prost(float, tag = "1")]
    pub x: f32,
    #[prost(float, tag = "2")]
    pub y: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum HandState {
    NoContact = 0,
    SelfContact = 1,
    AnotherPerson = 2,
    PortableObject = 3,
    StationaryObject = 4,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum HandSide {
    Left = 0,
    Right = 1,
}
