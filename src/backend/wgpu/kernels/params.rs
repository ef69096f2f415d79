//! Typed kernel parameters. Each kernel entry reads one `#[repr(C)]` struct
//! from its 256-byte uniform block at binding 0; the WGSL struct of the same
//! name mirrors it member by member. `kernel_params!` declares the Rust side
//! and records each field's name, offset, size and WGSL type, so that
//! `layout_tests` can hold the two layouts against each other (naga
//! reflects the WGSL side).

/// Bytes of one dispatch's parameter block (one uniform binding).
pub const PARAMS_BYTES: usize = 256;

/// One member of a parameter struct, as the layout test compares it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    /// The member's type as WGSL spells it (`u32`, `array<vec4<u32>, 2>`).
    pub wgsl: &'static str,
}

/// A parameter struct's name (the same in Rust and WGSL), size and members.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamsLayout {
    pub name: &'static str,
    pub size: usize,
    pub fields: &'static [Field],
}

/// A kernel parameter struct (declare it with `kernel_params!`).
pub trait KernelParams: bytemuck::Pod {
    const LAYOUT: &'static ParamsLayout;
}

/// Rust types a parameter field may have, with the WGSL type that mirrors it.
/// Uniform arrays need 16-byte elements, so arrays are of `vec4<u32>`.
pub trait WgslType {
    const WGSL: &'static str;
}

impl WgslType for u32 {
    const WGSL: &'static str = "u32";
}
impl WgslType for f32 {
    const WGSL: &'static str = "f32";
}
/// Four values (the concat's part ends).
impl WgslType for [u32; 4] {
    const WGSL: &'static str = "vec4<u32>";
}
/// Up to 8 per-axis values (shapes, strides of rank ≤ 6), indexed as `[ax >> 2u][ax & 3u]`.
impl WgslType for [[u32; 4]; 2] {
    const WGSL: &'static str = "array<vec4<u32>, 2>";
}

/// Declares parameter structs: `#[repr(C)]`, `Pod` (so bytemuck rejects
/// implicit padding: write it out as `_padN` fields, mirrored in WGSL), every
/// field public, and `KernelParams::LAYOUT` recording the fields.
macro_rules! kernel_params {
    ($($(#[$meta:meta])* pub struct $name:ident { $($(#[$fmeta:meta])* $field:ident: $ty:ty),* $(,)? })*) => {$(
        $(#[$meta])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
        pub struct $name {
            $($(#[$fmeta])* pub $field: $ty),*
        }

        impl $crate::backend::wgpu::kernels::params::KernelParams for $name {
            const LAYOUT: &'static $crate::backend::wgpu::kernels::params::ParamsLayout = &{
                use $crate::backend::wgpu::kernels::params::{Field, ParamsLayout, WgslType, PARAMS_BYTES};
                assert!(size_of::<$name>() <= PARAMS_BYTES, concat!(stringify!($name), " exceeds one parameter block"));
                ParamsLayout {
                    name: stringify!($name),
                    size: size_of::<$name>(),
                    fields: &[$(Field {
                        name: stringify!($field),
                        offset: core::mem::offset_of!($name, $field),
                        size: size_of::<$ty>(),
                        wgsl: <$ty as WgslType>::WGSL,
                    }),*],
                }
            };
        }
    )*};
}
pub(crate) use kernel_params;

/// A `usize` shape or count as a parameter word.
pub fn u(v: usize) -> u32 {
    u32::try_from(v).unwrap_or_else(|_| panic!("parameter {v} does not fit u32"))
}

/// Up to 8 per-axis values, padded with `fill`, as a `[[u32; 4]; 2]` field.
pub fn axes(v: &[usize], fill: usize) -> [[u32; 4]; 2] {
    assert!(v.len() <= 8, "{} axes do not fit a parameter field of 8", v.len());
    let mut a = [[u(fill); 4]; 2];
    for (i, &x) in v.iter().enumerate() {
        a[i >> 2][i & 3] = u(x);
    }
    a
}

/// One dispatch's parameter block: the struct's bytes and which struct it is
/// (checked against the entry's declared struct when the dispatch is pushed).
#[derive(Clone, Debug)]
pub struct Params {
    pub words: [u32; PARAMS_BYTES / 4],
    pub layout: &'static ParamsLayout,
}

impl Params {
    pub fn of<P: KernelParams>(p: &P) -> Self {
        let mut words = [0u32; PARAMS_BYTES / 4];
        bytemuck::cast_slice_mut::<u32, u8>(&mut words)[..size_of::<P>()].copy_from_slice(bytemuck::bytes_of(p));
        Params { words, layout: P::LAYOUT }
    }
}
