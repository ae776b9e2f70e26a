//! Topic names, metadata keys and the JSON schema of `/ground_truth/tags`.

pub const LIDAR_TOPIC: &str = "/lidar";
pub const TF_TOPIC: &str = "/tf";
pub const ACTORS_TOPIC: &str = "/ground_truth/actors";
pub const TAGS_TOPIC: &str = "/ground_truth/tags";

pub const MAP_FRAME: &str = "map";
pub const EGO_FRAME: &str = "ego";
pub const LIDAR_FRAME: &str = "lidar";

/// Name of the MCAP metadata record holding [`super::LogMeta`].
pub const META_NAME: &str = "sdvsearch.log";

pub const TAGS_SCHEMA_NAME: &str = "sdvsearch.GroundTruthTags";

/// JSON schema of one `/ground_truth/tags` message (documented in `docs/LOG_FORMAT.md`).
pub const TAGS_JSON_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "sdvsearch.GroundTruthTags",
  "description": "Ground-truth tag values of every actor at one timestep",
  "type": "object",
  "required": ["timestamp_ns", "actors"],
  "properties": {
    "timestamp_ns": {"type": "integer", "minimum": 0, "description": "log time in ns since the Unix epoch"},
    "actors": {
      "type": "array",
      "items": {
        "type": "object",
        "required": ["track_id", "tags"],
        "properties": {
          "track_id": {"type": "string"},
          "tags": {
            "type": "object",
            "description": "attribute name -> value; 0 or 1 for discrete attributes, m/s for speed",
            "additionalProperties": {"type": "number"}
          }
        }
      }
    }
  }
}"#;

/// Version of the log layout described in `docs/LOG_FORMAT.md`, stored in the metadata.
pub const LOG_FORMAT_VERSION: u32 = 1;
