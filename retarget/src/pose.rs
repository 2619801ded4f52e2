//! Head pose as unit quaternions `[x, y, z, w]` (glTF's order) in the character's frame:
//! +Y up, the face looking along +Z, +X the character's own left.

pub type Quat = [f32; 4];

pub const IDENTITY: Quat = [0.0, 0.0, 0.0, 1.0];

fn axis_angle(axis: [f32; 3], angle: f32) -> Quat {
    let (s, c) = (0.5 * angle).sin_cos();
    [axis[0] * s, axis[1] * s, axis[2] * s, c]
}

/// The rotation `a · b`: `b` applied first, then `a`.
pub fn mul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

pub fn conjugate(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

fn normalized(q: Quat) -> Quat {
    let n = q.iter().map(|c| c * c).sum::<f32>().sqrt();
    q.map(|c| c / n)
}

/// The head rotation of ARKit's Euler angles in radians: yaw about +Y (positive turns the
/// face towards the character's left), pitch about +X (positive lowers the chin), roll about
/// +Z; applied roll, then pitch, then yaw (`R = R_y R_x R_z`).
pub fn from_yaw_pitch_roll(yaw: f32, pitch: f32, roll: f32) -> Quat {
    let y = axis_angle([0.0, 1.0, 0.0], yaw);
    let x = axis_angle([1.0, 0.0, 0.0], pitch);
    let z = axis_angle([0.0, 0.0, 1.0], roll);
    normalized(mul(y, mul(x, z)))
}

/// The rotation of a 3x3 matrix (rows), made orthonormal first: MediaPipe's facial
/// transformation matrix carries the face's scale in its upper-left block.
pub fn from_matrix(m: [[f32; 3]; 3]) -> Option<Quat> {
    // Gram-Schmidt on the columns, in f64: the result is a proper rotation whatever the scale.
    let column = |c: usize| [m[0][c] as f64, m[1][c] as f64, m[2][c] as f64];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let unit = |a: [f64; 3]| {
        let n = dot(a, a).sqrt();
        (n > 1e-12).then(|| a.map(|x| x / n))
    };
    let x = unit(column(0))?;
    let y0 = column(1);
    let d = dot(x, y0);
    let y = unit([y0[0] - d * x[0], y0[1] - d * x[1], y0[2] - d * x[2]])?;
    let z = [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]];
    if dot(z, column(2)) <= 0.0 {
        return None; // a reflection, not a head pose
    }
    // r[row][col] with columns x, y, z.
    let r = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]];
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace > 0.0 {
        let s = 0.5 / (trace + 1.0).sqrt();
        [(r[2][1] - r[1][2]) * s, (r[0][2] - r[2][0]) * s, (r[1][0] - r[0][1]) * s, 0.25 / s]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt();
        [0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s, (r[2][1] - r[1][2]) / s]
    } else if r[1][1] > r[2][2] {
        let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt();
        [(r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s, (r[0][2] - r[2][0]) / s]
    } else {
        let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt();
        [(r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s, (r[1][0] - r[0][1]) / s]
    };
    Some(normalized(q.map(|c| c as f32)))
}

/// Rotates `p` by `q`.
pub fn rotate(q: Quat, p: [f32; 3]) -> [f32; 3] {
    let v = mul(mul(q, [p[0], p[1], p[2], 0.0]), conjugate(q));
    [v[0], v[1], v[2]]
}

/// The rotation from the zero pose to `q` (`q · zero⁻¹`), with a non-negative `w` so that
/// consecutive frames interpolate the short way.
pub fn relative_to(q: Quat, zero: Quat) -> Quat {
    let r = normalized(mul(q, conjugate(zero)));
    if r[3] < 0.0 {
        r.map(|c| -c)
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn yaw_turns_the_face_to_its_left_and_pitch_lowers_the_chin() {
        let quarter = std::f32::consts::FRAC_PI_2;
        assert!(close(rotate(from_yaw_pitch_roll(quarter, 0.0, 0.0), [0.0, 0.0, 1.0]), [1.0, 0.0, 0.0]));
        assert!(close(rotate(from_yaw_pitch_roll(0.0, quarter, 0.0), [0.0, 0.0, 1.0]), [0.0, -1.0, 0.0]));
        assert!(close(rotate(from_yaw_pitch_roll(0.0, 0.0, quarter), [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]));
    }

    #[test]
    fn a_scaled_matrix_gives_its_rotation_and_a_mirror_none() {
        let q = from_yaw_pitch_roll(0.3, -0.2, 0.1);
        let columns = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].map(|e| rotate(q, e));
        let scaled: [[f32; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| 2.5 * columns[c][r]));
        let back = from_matrix(scaled).unwrap();
        assert!(back.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-5), "{back:?} vs {q:?}");
        let mut mirrored = scaled;
        mirrored.iter_mut().for_each(|row| row[0] = -row[0]);
        assert!(from_matrix(mirrored).is_none());
    }

    #[test]
    fn relative_to_the_zero_pose() {
        let zero = from_yaw_pitch_roll(0.2, 0.1, 0.0);
        let r = relative_to(zero, zero);
        assert!(r.iter().zip(IDENTITY).all(|(a, b)| (a - b).abs() < 1e-6));
    }
}
