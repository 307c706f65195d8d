//! `closed_set!`: an enum and the list of all its variants, written once.
//!
//! A hand-kept `const ALL: [Kind; N]` beside an enum compiles when a variant
//! is added and forgotten in the list, and whatever iterates the list (the
//! sinks to start, the outboxes to scan) then silently skips the new one.
//! The macro declares both from one variant list, so they cannot drift.

/// Declares `enum $name { ... }` and `impl $name { pub const ALL: [$name; N] }`
/// with the variants in declaration order. Unit variants only.
#[macro_export]
macro_rules! closed_set {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis enum $name {
            $( $(#[$vmeta])* $variant ),+
        }

        impl $name {
            /// Every variant, in declaration order (generated with the enum).
            pub const ALL: [$name; [$(stringify!($variant)),+].len()] =
                [$( $name::$variant ),+];
        }
    };
}

#[cfg(test)]
mod tests {
    crate::closed_set! {
        /// A set with a variant more than any list written before it.
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        enum Colour {
            Red,
            Green,
            /// Documented variants keep their docs.
            Blue,
            Added,
        }
    }

    #[test]
    fn all_lists_every_variant_once_in_declaration_order() {
        assert_eq!(
            Colour::ALL,
            [Colour::Red, Colour::Green, Colour::Blue, Colour::Added]
        );
    }
}
