//! Copies a map file of an older format version (e.g. 1) into a new file of the current one,
//! never modifying the old file: `migrate-map OLD NEW [--codes f32|f16] [--projection ID]`.
//! (`docs/MAPFILE.md`, Versioning.)

use dejavu_index::{MapFile, MapFormat, Precision};

fn main() -> std::process::ExitCode {
    let run = || -> Result<usize, String> {
        let mut args = std::env::args().skip(1);
        let usage = "usage: migrate-map OLD NEW [--codes f32|f16] [--projection ID]";
        let old = args.next().ok_or(usage)?;
        let new = args.next().ok_or(usage)?;
        let mut format = MapFormat::default();
        while let Some(k) = args.next() {
            let v = args.next().ok_or(format!("{k} needs a value"))?;
            match k.as_str() {
                "--codes" => {
                    format.precision = v.parse::<Precision>().map_err(|e| e.to_string())?
                }
                "--projection" => format.projection = v,
                _ => return Err(format!("unknown argument {k}; {usage}")),
            }
        }
        MapFile::migrate(&old, &new, &format).map_err(|e| e.to_string())
    };
    match run() {
        Ok(n) => {
            println!("migrated {n} records");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("migrate-map: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
