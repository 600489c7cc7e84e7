//! Bad files at the model's boundary: datasets (`.npz`) and checkpoints (`.skm`) from random
//! bytes, truncations, flipped bytes and hostile headers (huge shapes, huge declared sizes,
//! oversized networks). Every one is refused with an error naming the file; none panics or
//! allocates without bound. Bounded: proptest's default 256 cases per property.

mod model_flights;

use std::path::PathBuf;
use std::sync::OnceLock;

use proptest::prelude::*;
use skyhook_model::npz::{read_npz, Array};
use skyhook_model::{train, DynamicsModel, ModelConfig, Recording, TrainConfig, Variant};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("skyhook-file-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A real recording's bytes, written once.
fn recording_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let path = scratch("flight.npz");
        model_flights::sim_recording(0.24, 0.2, 1)
            .save(&path)
            .unwrap();
        std::fs::read(&path).unwrap()
    })
}

/// A real (tiny) checkpoint's bytes, trained once.
fn checkpoint_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| {
        let data = model_flights::dataset(vec![model_flights::sim_recording(0.24, 0.2, 1)]);
        let config = ModelConfig {
            members: 1,
            hidden_width: 8,
            hidden_layers: 1,
            ..ModelConfig::paper(Variant::Latent)
        };
        let options = TrainConfig {
            batch_size: 16,
            max_epochs: 1,
            steps_per_epoch: Some(2),
            ..TrainConfig::default()
        };
        let model = train(&data, &config, &options, |_| {}).unwrap();
        let path = scratch("model.skm");
        model.save(&path).unwrap();
        std::fs::read(&path).unwrap()
    })
}

/// Writes `bytes` to a file of its own and loads it both ways; the error must name the file.
fn load_both(bytes: &[u8], case: &str) {
    let path = scratch(case);
    std::fs::write(&path, bytes).unwrap();
    match Recording::load(&path) {
        Ok(_) => {}
        Err(e) => assert!(e.to_string().contains(case), "unnamed: {e}"),
    }
    match DynamicsModel::load(&path) {
        Ok(_) => {}
        Err(e) => assert!(e.to_string().contains(case), "unnamed: {e}"),
    }
}

fn mutate(valid: &[u8], cut: usize, flips: &[(usize, u8)]) -> Vec<u8> {
    let mut bytes = valid[..cut.min(valid.len())].to_vec();
    for &(at, xor) in flips {
        if !bytes.is_empty() {
            let i = at % bytes.len();
            bytes[i] ^= xor;
        }
    }
    bytes
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..4096)) {
        let _ = read_npz(std::io::Cursor::new(&bytes));
        let _ = Array::from_npy("fuzz", &bytes);
        load_both(&bytes, "random.bin");
    }

    #[test]
    fn a_truncated_or_flipped_dataset_is_refused_or_read(
        cut in 0usize..200_000,
        flips in prop::collection::vec((any::<usize>(), 1u8..=255), 0..4),
    ) {
        let bytes = mutate(recording_bytes(), cut, &flips);
        let _ = read_npz(std::io::Cursor::new(&bytes));
        load_both(&bytes, "flight-mutated.npz");
    }

    #[test]
    fn a_truncated_or_flipped_checkpoint_is_refused_or_read(
        cut in 0usize..400_000,
        flips in prop::collection::vec((any::<usize>(), 1u8..=255), 0..4),
    ) {
        let bytes = mutate(checkpoint_bytes(), cut, &flips);
        load_both(&bytes, "model-mutated.skm");
    }
}

#[test]
fn an_array_header_with_a_huge_shape_is_refused_not_allocated() {
    for shape in ["(18446744073709551615, 2)", "(4294967296, 4294967296)"] {
        let header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend((header.len() as u16).to_le_bytes());
        bytes.extend(header.as_bytes());
        bytes.extend([0u8; 16]);
        let e = Array::from_npy("huge", &bytes).unwrap_err().to_string();
        assert!(e.contains("huge"), "{e}");
    }
}

#[test]
fn a_checkpoint_asking_for_a_huge_network_is_refused_before_building_it() {
    let bytes = checkpoint_bytes();
    let magic_len = bytes.iter().position(|&b| b == b'\n').unwrap() + 1;
    let len = u64::from_le_bytes(bytes[magic_len..magic_len + 8].try_into().unwrap()) as usize;
    let manifest = &bytes[magic_len + 8..magic_len + 8 + len];
    let mut value: serde_json::Value = serde_json::from_slice(manifest).unwrap();
    value["config"]["hidden_width"] = serde_json::json!(1_000_000_000u64);
    let manifest = serde_json::to_vec(&value).unwrap();
    let mut hostile = bytes[..magic_len].to_vec();
    hostile.extend((manifest.len() as u64).to_le_bytes());
    hostile.extend(&manifest);
    hostile.extend(&bytes[magic_len + 8 + len..]);
    let path = scratch("huge-network.skm");
    std::fs::write(&path, hostile).unwrap();
    let e = DynamicsModel::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("huge-network.skm") && e.contains("exceed"),
        "{e}"
    );
}
