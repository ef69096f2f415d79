//! The kernel parameter contract, Rust against WGSL: every family's shader
//! (each reduction build) is parsed and validated with naga, and for every
//! `Entry` the uniform struct its entry point reads at binding 0 must be the
//! Rust struct of the same name, member for member (name, order, offset,
//! size, type) and in total size. Every WGSL entry point must be an `Entry`.
//! No adapter needed: this reads the shader text only.

use wgpu::naga;

use crate::backend::wgpu::kernels::params::ParamsLayout;
use crate::backend::wgpu::pipelines::{module_source, Entry, Family};

fn scalar(s: naga::Scalar) -> String {
    match (s.kind, s.width) {
        (naga::ScalarKind::Uint, 4) => "u32".into(),
        (naga::ScalarKind::Sint, 4) => "i32".into(),
        (naga::ScalarKind::Float, 4) => "f32".into(),
        _ => format!("{s:?}"),
    }
}

/// A type as WGSL spells it (as `WgslType::WGSL` does), or its naga form where neither has it.
fn wgsl_type(module: &naga::Module, ty: naga::Handle<naga::Type>) -> String {
    match &module.types[ty].inner {
        naga::TypeInner::Scalar(s) => scalar(*s),
        naga::TypeInner::Vector { size, scalar: s } => format!("vec{}<{}>", *size as u8, scalar(*s)),
        naga::TypeInner::Array { base, size: naga::ArraySize::Constant(n), .. } => format!("array<{}, {n}>", wgsl_type(module, *base)),
        other => format!("{other:?}"),
    }
}

/// Parses and validates a module as the device would take it (subgroup ops included).
fn validated(family: Family, subgroups: bool) -> Result<(naga::Module, naga::valid::ModuleInfo), String> {
    let src = module_source(family, subgroups);
    let what = format!("shaders/{family:?} (subgroups: {subgroups})");
    let module = naga::front::wgsl::parse_str(&src).map_err(|e| format!("{what}: {}", e.emit_to_string(&src)))?;
    let mut validator = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
    validator.subgroup_stages(naga::valid::ShaderStages::COMPUTE).subgroup_operations(naga::valid::SubgroupOperationSet::all());
    let info = validator.validate(&module).map_err(|e| format!("{what}: {}", e.emit_to_string(&src)))?;
    Ok((module, info))
}

/// The differences between the Rust layout and the WGSL struct `ty` (none: they agree).
fn layout_diff(module: &naga::Module, ty: naga::Handle<naga::Type>, rust: &ParamsLayout) -> Vec<String> {
    let t = &module.types[ty];
    let name = t.name.as_deref().unwrap_or("<unnamed>");
    let naga::TypeInner::Struct { members, span } = &t.inner else {
        return vec![format!("reads {name}, not a struct")];
    };
    let mut diff = vec![];
    if name != rust.name {
        diff.push(format!("reads WGSL struct {name}, the Rust side declares {}", rust.name));
    }
    if *span as usize != rust.size {
        diff.push(format!("WGSL size {span} bytes, Rust {} bytes", rust.size));
    }
    for i in 0..members.len().max(rust.fields.len()) {
        let w = members.get(i).map(|m| {
            let size = module.types[m.ty].inner.size(module.to_ctx()) as usize;
            (m.name.as_deref().unwrap_or("<unnamed>"), m.offset as usize, size, wgsl_type(module, m.ty))
        });
        let r = rust.fields.get(i).map(|f| (f.name, f.offset, f.size, f.wgsl.to_string()));
        if w != r {
            let show = |x: Option<(&str, usize, usize, String)>| match x {
                Some((n, o, s, t)) => format!("{n}: {t} at {o} ({s} bytes)"),
                None => "nothing".into(),
            };
            diff.push(format!("member {i}: WGSL {}, Rust {}", show(w), show(r)));
        }
    }
    diff
}

/// The checks of one family build, as failure lines.
fn check_family(family: Family, subgroups: bool) -> Vec<String> {
    let (module, info) = match validated(family, subgroups) {
        Ok(m) => m,
        Err(e) => return vec![e],
    };
    let mut failures = vec![];
    let entries: Vec<Entry> = Entry::ALL.iter().copied().filter(|e| e.family() == family).collect();
    // A family that appends to another also holds that one's entry points (and so on up).
    let ancestors: Vec<Family> = std::iter::successors(family.extends(), |f| f.extends()).collect();
    let inherited: Vec<Entry> = Entry::ALL.iter().copied().filter(|e| ancestors.contains(&e.family())).collect();
    for ep in &module.entry_points {
        if !entries.iter().chain(&inherited).any(|e| e.name() == ep.name) {
            failures.push(format!("shaders/{family:?}: entry point {} is not an `Entry`", ep.name));
        }
    }
    for entry in entries {
        let Some(index) = module.entry_points.iter().position(|ep| ep.name == entry.name()) else {
            failures.push(format!("{entry:?}: no entry point {} in shaders/{family:?}", entry.name()));
            continue;
        };
        let ep_info = info.get_entry_point(index);
        let params: Vec<_> = module
            .global_variables
            .iter()
            .filter(|(h, v)| {
                !ep_info[*h].is_empty()
                    && v.space == naga::AddressSpace::Uniform
                    && v.binding == Some(naga::ResourceBinding { group: 0, binding: 0 })
            })
            .collect();
        let [(_, var)] = params.as_slice() else {
            failures.push(format!("{entry:?} ({}): reads {} uniforms at binding 0, not one", entry.name(), params.len()));
            continue;
        };
        for d in layout_diff(&module, var.ty, entry.params()) {
            failures.push(format!("{entry:?} ({}, subgroups: {subgroups}): {d}", entry.name()));
        }
    }
    failures
}

#[test]
fn every_entry_reads_the_params_struct_it_is_given() {
    let mut families: Vec<Family> = vec![];
    for e in Entry::ALL {
        if !families.contains(&e.family()) {
            families.push(e.family());
        }
    }
    let mut failures = vec![];
    for &family in &families {
        for subgroups in [false, true] {
            failures.extend(check_family(family, subgroups));
        }
    }
    assert!(failures.is_empty(), "kernel parameter layouts disagree:\n{}", failures.join("\n"));
    eprintln!("{} entries over {} families checked, both reduction builds", Entry::ALL.len(), families.len());
}

#[test]
fn params_bytes_are_the_struct_fields() {
    // Params::of copies the struct's bytes to the front of the block, the rest stays zero.
    use crate::backend::wgpu::kernels::linear::LinearParams;
    use crate::backend::wgpu::kernels::params::{KernelParams, Params};
    let p = LinearParams {
        m: 3,
        k: 5,
        n: 7,
        n0: 11,
        nc: 13,
        ldw: 17,
        has_bias: 1,
        has_res: 0,
        gate_len: 23,
        gate_stride_b: 29,
        gate_stride_r: 31,
        gate_offset: 37,
        mod_len: 41,
        mod_eps: 0.5,
        scale_offset: 43,
        scale_stride_b: 47,
        scale_stride_r: 53,
        shift_offset: 59,
        shift_stride_b: 61,
        shift_stride_r: 67,
        cat_rows: 71,
        cat_lead: 73,
        cat_other_rows: 79,
        euler_step: 83,
        euler_offset: 89,
        euler_run: 97,
        euler_stride: 101,
    };
    let words = Params::of(&p).words;
    let offsets: Vec<usize> = LinearParams::LAYOUT.fields.iter().map(|f| f.offset / 4).collect();
    assert_eq!(offsets, (0..27).collect::<Vec<_>>());
    let eps = 0.5f32.to_bits();
    assert_eq!(words[..27], [3, 5, 7, 11, 13, 17, 1, 0, 23, 29, 31, 37, 41, eps, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97, 101]);
    assert!(words[27..].iter().all(|&w| w == 0));
}
