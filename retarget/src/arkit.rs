//! ARKit's 52 blendshape coefficients (Apple `ARFaceAnchor.BlendShapeLocation`), the shared
//! vocabulary of Live Link Face, MediaPipe's FaceLandmarker and ARKit-named rigs. Left and
//! right are the subject's own sides.

/// The 52 names in alphabetical order, which is also the order of the bundled human face
/// rig's morph targets (`assets/ict-arkit-face.glb`) and of g_ψ's input. `tongueOut` sorts
/// last: the first [`RIG_COEFFICIENTS`] are the ones the rig (and MediaPipe) has.
pub const NAMES: [&str; 52] = [
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "eyeBlinkLeft",
    "eyeBlinkRight",
    "eyeLookDownLeft",
    "eyeLookDownRight",
    "eyeLookInLeft",
    "eyeLookInRight",
    "eyeLookOutLeft",
    "eyeLookOutRight",
    "eyeLookUpLeft",
    "eyeLookUpRight",
    "eyeSquintLeft",
    "eyeSquintRight",
    "eyeWideLeft",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawOpen",
    "jawRight",
    "mouthClose",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthFunnel",
    "mouthLeft",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthPucker",
    "mouthRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// How many of [`NAMES`] the human face rig and MediaPipe have (all but `tongueOut`).
pub const RIG_COEFFICIENTS: usize = 51;

/// One frame's coefficients, indexed as [`NAMES`].
pub type Coefficients = [f32; 52];

/// The index of an ARKit name, as ARKit spells it (`jawOpen`) or as Live Link Face does
/// (`JawOpen`: the first letter capitalised).
pub fn index(name: &str) -> Option<usize> {
    let mut chars = name.chars();
    let first = chars.next()?;
    let camel: String = first.to_lowercase().chain(chars).collect();
    NAMES.iter().position(|n| *n == camel)
}

/// The name of the other side's coefficient (`eyeBlinkLeft` → `eyeBlinkRight`); itself for
/// a coefficient with no side (`jawOpen`).
pub fn mirror(i: usize) -> usize {
    let name = NAMES[i];
    let other = if let Some(stem) = name.strip_suffix("Left") {
        format!("{stem}Right")
    } else if let Some(stem) = name.strip_suffix("Right") {
        format!("{stem}Left")
    } else {
        return i;
    };
    index(&other).unwrap_or(i)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_sorted_unique_and_tongue_out_is_last() {
        assert!(NAMES.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(NAMES[RIG_COEFFICIENTS], "tongueOut");
    }

    #[test]
    fn live_link_spellings_and_sides() {
        assert_eq!(index("JawOpen"), index("jawOpen"));
        assert_eq!(index("EyeBlinkLeft").map(|i| NAMES[i]), Some("eyeBlinkLeft"));
        assert_eq!(index("HeadYaw"), None);
        let blink = index("eyeBlinkLeft").unwrap();
        assert_eq!(NAMES[mirror(blink)], "eyeBlinkRight");
        assert_eq!(mirror(mirror(blink)), blink);
        let jaw = index("jawOpen").unwrap();
        assert_eq!(mirror(jaw), jaw);
    }
}
