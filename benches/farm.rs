fn main() {
    println!("bench farm: not implemented yet");
}
