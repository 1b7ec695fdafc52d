//! The one error type of the model crate: every variant names the link or joint at fault.

/// Why a URDF could not be turned into a [`crate::RobotModel`].
///
/// Errors from [`crate::RobotModel::from_urdf_file`] are wrapped in [`ModelError::InFile`], so that the
/// message starts with the file path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The file could not be read.
    #[error("{path}: cannot read the file: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// The XML is malformed or urdf-rs rejected it.
    #[error("not a valid URDF: {message}")]
    Parse {
        /// What the parser said.
        message: String,
    },
    /// A link moved by a revolute joint has no `<inertial>` (or a non-positive mass).
    #[error("link '{link}' is moved by a joint but has no valid <inertial> ({reason})")]
    MissingInertial {
        /// The link.
        link: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// A revolute joint has no `<limit>` or the limit is incomplete or inconsistent.
    #[error("joint '{joint}' has no valid <limit> ({reason})")]
    MissingLimit {
        /// The joint.
        joint: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// A revolute joint has no `<axis xyz=..>` or a zero axis.
    #[error("joint '{joint}' has no valid <axis> ({reason})")]
    MissingAxis {
        /// The joint.
        joint: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// Two links or two joints share a name.
    #[error("the name '{name}' is used by two {kind} elements")]
    DuplicateName {
        /// The repeated name.
        name: String,
        /// "link" or "joint".
        kind: &'static str,
    },
    /// The requested tip frame is not a link of the chain.
    #[error("unknown tip frame '{tip}' (links: {known})")]
    UnknownTip {
        /// The requested name.
        tip: String,
        /// The valid names, comma separated.
        known: String,
    },
    /// The links do not form one serial chain.
    #[error("the kinematic tree is not a serial chain at link '{link}': {reason}")]
    NotSerial {
        /// The link where the chain branches, breaks or is referenced but missing.
        link: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// The chain does not have exactly 7 revolute joints.
    #[error("expected {expected} revolute joints, found {found}")]
    WrongDof {
        /// How many revolute joints the chain has.
        found: usize,
        /// [`crate::NV`].
        expected: usize,
    },
    /// A joint type other than revolute or fixed.
    #[error(
        "joint '{joint}' has the unsupported type '{kind}' (only revolute and fixed are supported)"
    )]
    UnsupportedJoint {
        /// The joint.
        joint: String,
        /// Its type as written in the URDF.
        kind: String,
    },
    /// A numeric value that is NaN, infinite or out of its range (e.g. a capsule radius <= 0).
    #[error("{element}: {reason}")]
    BadValue {
        /// The link or joint (and sub-element) holding the value.
        element: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// The collision capsules do not follow the convention: one per moving link and the hand.
    #[error(
        "link '{link}': {reason} (nscbf needs one <collision> capsule per moving link and one on the hand, \
         docs/model.md)"
    )]
    Capsules {
        /// The link at fault.
        link: String,
        /// What exactly is wrong.
        reason: String,
    },
    /// The tip is moved by too few joints: its Jacobian is rank-deficient at every configuration.
    #[error(
        "tip frame '{tip}' is moved by {joints} joint(s); the 6-dimensional Cartesian task needs at least \
         {needed} (its Jacobian would be singular everywhere)"
    )]
    SingularTip {
        /// The requested tip.
        tip: String,
        /// Revolute joints between the root and the tip.
        joints: usize,
        /// The least that gives a full-rank Jacobian.
        needed: usize,
    },
    /// Any of the above, found while loading the file `path`.
    #[error("{path}: {source}")]
    InFile {
        /// The file.
        path: String,
        /// The error found in it.
        source: Box<ModelError>,
    },
}
