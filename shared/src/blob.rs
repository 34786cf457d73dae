//! Arrays of numbers stored as SQLite blobs (the map bundle, the network-output cache):
//! the values' bytes in memory order, which is little-endian on every target the toolkit
//! builds for. Reading checks that the length is a whole number of values.

use bytemuck::Pod;
use half::f16;

const _: () = assert!(cfg!(target_endian = "little"), "blobs are little-endian arrays");

/// The bytes of `values`.
pub fn to_bytes<T: Pod>(values: &[T]) -> Vec<u8> {
    bytemuck::cast_slice(values).to_vec()
}

/// The values in `bytes`; `None` when its length is not a multiple of the value size.
pub fn from_bytes<T: Pod>(bytes: &[u8]) -> Option<Vec<T>> {
    bytes.len().is_multiple_of(std::mem::size_of::<T>()).then(|| bytemuck::pod_collect_to_vec(bytes))
}

/// `values` rounded to half precision (descriptors in the bundle).
pub fn to_f16_bytes(values: &[f32]) -> Vec<u8> {
    let halves: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
    to_bytes(&halves)
}

/// The inverse of [`to_f16_bytes`].
pub fn from_f16_bytes(bytes: &[u8]) -> Option<Vec<f32>> {
    from_bytes::<f16>(bytes).map(|h| h.into_iter().map(f16::to_f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_partial_values() {
        let v = [1.5f32, -2.0, 3.25];
        let b = to_bytes(&v);
        assert_eq!(b.len(), 12);
        assert_eq!(b[..4], 1.5f32.to_le_bytes());
        assert_eq!(from_bytes::<f32>(&b).unwrap(), v);
        assert!(from_bytes::<f32>(&b[..11]).is_none());
        assert_eq!(from_bytes::<i64>(&to_bytes(&[-1i64, 7])).unwrap(), vec![-1, 7]);
        assert_eq!(from_f16_bytes(&to_f16_bytes(&v)).unwrap(), v);
        assert!(from_f16_bytes(&[0u8; 3]).is_none());
    }
}
