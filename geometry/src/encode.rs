//! The canonical binary form of a [`Mesh`] stored in Parquet shards (the `mesh` column of
//! `import` and `align`), so no later stage re-parses OBJ or glTF.
//!
//! Little-endian, in this order:
//!
//! | bytes            | content                                                     |
//! |------------------|-------------------------------------------------------------|
//! | 4                | magic `RHM1`                                                |
//! | 4 x u32          | vertex count V, triangle count T, flags, reserved (0)       |
//! | V x 3 x f32      | positions                                                   |
//! | T x 3 x u32      | triangles                                                   |
//! | V x 3 x f32      | colours, if flags & 1                                       |
//! | V x 2 x f32      | uvs (glTF convention), if flags & 2                         |
//! | 2 x u32 + W*H*4  | texture width, height, RGBA8 rows top to bottom, if flags & 4 |
//! | V x u8           | vertex labels, if flags & 8                                 |
//! | T x u8           | face labels, if flags & 16                                  |
//!
//! Normals are not stored: they are recomputed on decoding, as on reading a file.

use crate::mesh::{Mesh, Texture};

const MAGIC: &[u8; 4] = b"RHM1";

pub fn encode(mesh: &Mesh) -> Vec<u8> {
    let flags = u32::from(mesh.colors.is_some())
        | u32::from(mesh.uvs.is_some()) << 1
        | u32::from(mesh.texture.is_some()) << 2
        | u32::from(mesh.vertex_labels.is_some()) << 3
        | u32::from(mesh.face_labels.is_some()) << 4;
    let mut out = Vec::with_capacity(20 + mesh.positions.len() * 32 + mesh.triangles.len() * 13);
    out.extend_from_slice(MAGIC);
    for v in [mesh.positions.len() as u32, mesh.triangles.len() as u32, flags, 0] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let floats = |out: &mut Vec<u8>, values: &mut dyn Iterator<Item = f32>| {
        values.for_each(|f| out.extend_from_slice(&f.to_le_bytes()))
    };
    floats(&mut out, &mut mesh.positions.iter().flatten().copied());
    mesh.triangles.iter().flatten().for_each(|i| out.extend_from_slice(&i.to_le_bytes()));
    if let Some(colors) = &mesh.colors {
        floats(&mut out, &mut colors.iter().flatten().copied());
    }
    if let Some(uvs) = &mesh.uvs {
        floats(&mut out, &mut uvs.iter().flatten().copied());
    }
    if let Some(t) = &mesh.texture {
        out.extend_from_slice(&t.width.to_le_bytes());
        out.extend_from_slice(&t.height.to_le_bytes());
        out.extend_from_slice(&t.rgba);
    }
    if let Some(labels) = &mesh.vertex_labels {
        out.extend_from_slice(labels);
    }
    if let Some(labels) = &mesh.face_labels {
        out.extend_from_slice(labels);
    }
    out
}

#[derive(Debug, thiserror::Error)]
#[error("not an RHM1 mesh: {0}")]
pub struct DecodeError(String);

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.bytes.len())
            .ok_or_else(|| DecodeError(format!("truncated at byte {}", self.pos)))?;
        let slice = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(slice)
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    fn f32s<const N: usize>(&mut self, count: usize) -> Result<Vec<[f32; N]>, DecodeError> {
        let bytes = self.take(count * N * 4)?;
        Ok(bytes
            .chunks_exact(N * 4)
            .map(|c| std::array::from_fn(|k| f32::from_le_bytes(c[k * 4..k * 4 + 4].try_into().expect("4 bytes"))))
            .collect())
    }
}

pub fn decode(bytes: &[u8]) -> Result<Mesh, DecodeError> {
    let mut r = Reader { bytes, pos: 0 };
    if r.take(4)? != MAGIC {
        return Err(DecodeError("bad magic".into()));
    }
    let (v, t, flags, _) = (r.u32()? as usize, r.u32()? as usize, r.u32()?, r.u32()?);
    let positions = r.f32s::<3>(v)?;
    let triangles = r
        .take(t * 12)?
        .chunks_exact(12)
        .map(|c| std::array::from_fn(|k| u32::from_le_bytes(c[k * 4..k * 4 + 4].try_into().expect("4 bytes"))))
        .collect();
    let colors = if flags & 1 != 0 { Some(r.f32s::<3>(v)?) } else { None };
    let uvs = if flags & 2 != 0 { Some(r.f32s::<2>(v)?) } else { None };
    let texture = if flags & 4 != 0 {
        let (width, height) = (r.u32()?, r.u32()?);
        Some(Texture { width, height, rgba: r.take(width as usize * height as usize * 4)?.to_vec() })
    } else {
        None
    };
    let vertex_labels = if flags & 8 != 0 { Some(r.take(v)?.to_vec()) } else { None };
    let face_labels = if flags & 16 != 0 { Some(r.take(t)?.to_vec()) } else { None };
    let mut mesh = Mesh { positions, triangles, colors, uvs, texture, vertex_labels, face_labels, normals: Vec::new() };
    if mesh.triangles.iter().flatten().any(|&i| i as usize >= v) {
        return Err(DecodeError("triangle index out of range".into()));
    }
    mesh.compute_normals();
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_every_attribute() {
        let mut mesh = crate::shapes::quad(0.0, 1.0, 0.0, 1.0, 0.0);
        mesh.colors = Some(vec![[0.5, 0.25, 1.0]; 4]);
        mesh.texture = Some(Texture { width: 1, height: 2, rgba: vec![1, 2, 3, 4, 5, 6, 7, 8] });
        mesh.vertex_labels = Some(vec![0, 1, 2, 3]);
        mesh.face_labels = Some(vec![7, 9]);
        let bytes = encode(&mesh);
        assert_eq!(decode(&bytes).unwrap(), mesh);
        assert!(decode(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode(b"nope").is_err());
    }
}
